//! `stereoct serve` against a real HTTP client on 127.0.0.1: status codes, PNG sizes,
//! errors, the token, limits, the event stream while another process appends, the page in
//! headless Chromium, and a bounded load benchmark (ignored; run on request).
#![allow(clippy::unwrap_used)]

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use stereoct_ingest::pipeline::{IngestOptions, ingest};
use stereoct_ingest::synth::{self, SynthParams};

mod common;
use common::{bin, run};

/// A synthetic build of 6 layers and its store with the first `layers` of them.
fn make_store(dir: &Path, layers: u32) -> PathBuf {
    let params = SynthParams {
        layers: 6,
        seed: 1,
        ..SynthParams::default()
    };
    synth::synth(&dir.join("build"), &params, &|| {}).unwrap();
    let mut opts = IngestOptions::new(dir.join("s.zarr"));
    opts.force = true;
    opts.layers = Some((1, layers));
    ingest(&dir.join("build"), &opts, &|| {}).unwrap();
    dir.join("s.zarr")
}

/// One store shared by the tests that only read.
fn sample() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| make_store(&common::fixture_dir("serve"), 6))
}

/// A running `stereoct serve`, killed when dropped.
struct Server {
    child: Child,
    addr: SocketAddr,
    /// The address line printed on start.
    line: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(store: &Path, extra: &[&str]) -> Server {
    let mut child = bin()
        .arg("serve")
        .arg(store)
        .args(["--port", "0"])
        // The CPU reference unless the caller names a backend: it runs everywhere.
        .args(if extra.contains(&"--backend") {
            &[][..]
        } else {
            &["--backend", "cpu"][..]
        })
        .args(extra)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    let hostport = url
        .trim_start_matches("http://")
        .split('/')
        .next()
        .unwrap()
        .replace("0.0.0.0", "127.0.0.1");
    Server {
        child,
        addr: hostport.parse().unwrap(),
        line,
    }
}

struct Resp {
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Resp {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }
    fn png_size(&self) -> (u32, u32) {
        assert_eq!(self.header("content-type"), Some("image/png"));
        let img = image::load_from_memory(&self.body).unwrap();
        (img.width(), img.height())
    }
}

/// Undoes chunked transfer coding.
fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(std::str::from_utf8(&b[..eol]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 4 + n..];
    }
}

/// A plain HTTP/1.1 request; the connection closes after the answer.
fn request(addr: SocketAddr, target: &str, headers: &[(&str, &str)]) -> Resp {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let mut req = format!("GET {target} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    // Up to the end of the headers, then Content-Length bytes (or to the close).
    let mut raw = Vec::new();
    let mut buf = [0u8; 65536];
    let split = loop {
        if let Some(p) = raw.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
        let n = s.read(&mut buf).unwrap();
        assert!(n > 0, "closed before the end of the headers");
        raw.extend_from_slice(&buf[..n]);
    };
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let mut lines = head.lines();
    let status = lines.next().unwrap().split_whitespace().nth(1).unwrap();
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
        .collect();
    let length = headers
        .iter()
        .find(|(k, _)| k.eq_ignore_ascii_case("content-length"))
        .map(|(_, v)| v.parse::<usize>().unwrap());
    match length {
        Some(n) => {
            while raw.len() < split + 4 + n {
                let k = s.read(&mut buf).unwrap();
                assert!(k > 0, "closed before the end of the body");
                raw.extend_from_slice(&buf[..k]);
            }
        }
        None => {
            s.read_to_end(&mut raw).unwrap();
        }
    }
    let mut body = raw[split + 4..].to_vec();
    if headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"))
    {
        body = dechunk(&body);
    }
    Resp {
        status: status.parse().unwrap(),
        headers,
        body,
    }
}

fn get(addr: SocketAddr, target: &str) -> Resp {
    request(addr, target, &[])
}

fn error_of(r: &Resp, status: u16) -> String {
    assert_eq!(r.status, status, "{}", String::from_utf8_lossy(&r.body));
    let v = r.json();
    assert_eq!(v["status"], status);
    v["error"].as_str().unwrap().to_string()
}

#[test]
fn api_answers_with_pngs_json_and_reasons() {
    let store = sample();
    let s = serve(store, &["--max-size", "800x600"]);
    assert!(s.line.contains("cpu reference"), "{}", s.line);

    let page = get(s.addr, "/");
    assert_eq!(page.status, 200);
    assert!(
        page.header("content-type")
            .unwrap()
            .starts_with("text/html")
    );
    assert!(String::from_utf8_lossy(&page.body).contains("/api/render.png"));

    // /api/info is `stereoct info --json`, plus what the server says about itself.
    let mut info = get(s.addr, "/api/info").json();
    assert_eq!(info["server"]["max_size"], serde_json::json!([800, 600]));
    info.as_object_mut().unwrap().remove("server");
    let (code, out, err) = run(&["info", store.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        info,
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    );

    let a = get(
        s.addr,
        "/api/render.png?size=320x240&azimuth=-60&preset=enhanced",
    );
    assert_eq!(a.status, 200);
    assert_eq!(a.png_size(), (320, 240));
    assert_eq!(a.header("x-cache"), Some("miss"));
    let b = get(
        s.addr,
        "/api/render.png?size=320x240&azimuth=30&preset=enhanced",
    );
    assert_eq!(b.png_size(), (320, 240));
    assert_ne!(a.body, b.body, "two azimuths gave the same image");
    // The same request again comes from the cache, byte for byte.
    let a2 = get(
        s.addr,
        "/api/render.png?size=320x240&azimuth=-60&preset=enhanced",
    );
    assert_eq!(a2.header("x-cache"), Some("hit"));
    assert_eq!(a.body, a2.body);
    // The same view through the key order and encoding a browser may choose.
    let a3 = get(
        s.addr,
        "/api/render.png?preset=enhanced&azimuth=%2D60&size=320x240",
    );
    assert_eq!(a.body, a3.body);
    // Another channel and a layer range are other images, still the asked size.
    let t = get(
        s.addr,
        "/api/render.png?size=200x150&preset=thickness&layers=2..4&range_um=-50,150&mode=mip",
    );
    assert_eq!(t.png_size(), (200, 150));
    // Exactly the largest size is fine.
    assert_eq!(
        get(s.addr, "/api/render.png?size=800x600&annotate=off").png_size(),
        (800, 600)
    );

    // Bad values and keys: 400 with the reason.
    for (target, needle) in [
        ("/api/render.png?azimuth=abc", "azimuth: expected a number"),
        ("/api/render.png?bogus=1", "unknown key \"bogus\""),
        ("/api/render.png?elevation=91", "elevation"),
        ("/api/render.png?size=801x600", "--max-size 800x600"),
        ("/api/render.png?size=8x8", "16-8192"),
        ("/api/render.png?channel=nope", "unknown channel"),
        ("/api/render.png?layers=5..2", "empty layer range"),
        (
            "/api/render.png?size=64x64&layers=5..9",
            "layer 7 is not in the store",
        ),
        ("/api/render.png?zoom=1&zoom=2", "twice"),
        ("/api/map.png?layer=2&channel=geometry", "unknown channel"),
        ("/api/map.png?layer=two", "layer: expected a number"),
        ("/api/map.png?layer=2&width=100", "width 100"),
        ("/api/value?layer=2&x_mm=1", "y_mm is required"),
        ("/api/value?layer=2&x_mm=-50&y_mm=1", "outside the grid"),
        ("/api/value?layer=2&x_mm=inf&y_mm=1", "finite"),
        ("/api/info?x=1", "unknown key \"x\""),
    ] {
        let m = error_of(&get(s.addr, target), 400);
        assert!(m.contains(needle), "{target}: {m}");
    }
    // Unknown layers, paths and every traversal: 404, and no file is ever read.
    let m = error_of(&get(s.addr, "/api/map.png?layer=99"), 404);
    assert!(m.contains("layer 99 is not in the store"), "{m}");
    for target in [
        "/api/nothing",
        "/index.html",
        "/../../../../etc/passwd",
        "/api/../../Cargo.toml",
        "/%2e%2e/%2e%2e/etc/passwd",
        "/api/render.png/../../s.zarr/zarr.json",
        "/s.zarr/zarr.json",
    ] {
        let r = get(s.addr, target);
        error_of(&r, 404);
        assert!(!String::from_utf8_lossy(&r.body).contains("root:"));
    }

    // Maps and hover values of a layer.
    let m = get(s.addr, "/api/map.png?layer=3&channel=thickness&width=400");
    assert_eq!(m.status, 200);
    let (mw, _) = m.png_size();
    // The same figure as `stereoct maps` draws.
    let dir = tempfile::tempdir().unwrap();
    let (code, _, err) = run(&[
        "maps",
        store.to_str().unwrap(),
        "--layer",
        "3",
        "--channel",
        "thickness",
        "--width",
        "400",
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let cli = image::open(dir.path().join("layer-0003-thickness.png"))
        .unwrap()
        .to_rgba8();
    assert!(cli == image::load_from_memory(&m.body).unwrap().to_rgba8());
    let plot: Vec<f64> = m
        .header("x-map-plot-px")
        .unwrap()
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert!(
        plot[0] > 0.0 && plot[2] < mw as f64 && plot[1] < plot[3],
        "{plot:?}"
    );
    let v = get(s.addr, "/api/value?layer=3&x_mm=20&y_mm=20").json();
    let node = v["node_mm"].as_array().unwrap();
    assert!((node[0].as_f64().unwrap() - 20.0).abs() <= 0.121, "{v}");
    for c in [
        "unfused",
        "fused",
        "thickness",
        "densification",
        "fused_thickness",
        "height",
    ] {
        assert!(v["values_um"].get(c).is_some(), "{c} missing: {v}");
    }
    // The value is the stored one: the same node read from the store directly.
    let st = stereoct_ingest::store::Store::open(store).unwrap();
    let map = st
        .read_map(stereoct_ingest::store::Channel::Thickness, 3)
        .unwrap();
    let [i, j] = [
        v["node"][0].as_u64().unwrap(),
        v["node"][1].as_u64().unwrap(),
    ];
    let want = map.get(i as usize, j as usize);
    if want.is_finite() {
        let got = v["values_um"]["thickness"].as_f64().unwrap();
        assert!(
            (got - f64::from(want) * 1000.0).abs() < 1e-3,
            "{got} vs {want}"
        );
    }

    let stats = get(s.addr, "/api/stats").json();
    let (code, out, _) = run(&["stats", store.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0);
    assert_eq!(
        stats,
        serde_json::from_str::<serde_json::Value>(&out).unwrap()
    );
    let an = get(s.addr, "/api/anomalies").json();
    assert_eq!(an["layers"], serde_json::json!([1, 2, 3, 4, 5, 6]));
    assert!(an["anomalies"].is_array());

    // A query longer than the limit: 414 before anything parses it.
    let long = format!("/api/render.png?title={}", "a".repeat(5000));
    error_of(&get(s.addr, &long), 414);
}

#[test]
fn render_from_url_reproduces_the_servers_image() {
    let store = sample();
    let s = serve(store, &[]);
    let q = "size=256x192&azimuth=-20&elevation=50&zoom=1.3&preset=overlay&threshold_um=20";
    let served = get(s.addr, &format!("/api/render.png?{q}"));
    assert_eq!(served.status, 200);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("v.png");
    // The page's own URL, page keys and all.
    let url = format!("http://{}/?{q}&layer=3", s.addr);
    let (code, _, err) = run(&[
        "render",
        store.to_str().unwrap(),
        "--from-url",
        &url,
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let a = image::load_from_memory(&served.body).unwrap().to_rgba8();
    let b = image::open(&out).unwrap().to_rgba8();
    assert_eq!(a.dimensions(), (256, 192));
    assert!(a == b, "render --from-url differs from the served image");
    // A bad URL is a usage error naming the flag.
    let (code, _, err) = run(&[
        "render",
        store.to_str().unwrap(),
        "--from-url",
        "http://x/?azimuth=north",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 2);
    assert!(
        err.contains("--from-url") && err.contains("azimuth"),
        "{err}"
    );
}

#[test]
fn another_address_needs_the_token_and_every_request_checks_it() {
    let store = sample();
    let (code, _, err) = run(&["serve", store.to_str().unwrap(), "--bind", "0.0.0.0"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--token"), "{err}");
    let (code, _, err) = run(&[
        "serve",
        store.to_str().unwrap(),
        "--bind",
        "0.0.0.0",
        "--token",
        "short",
    ]);
    assert_eq!(code, 2, "{err}");

    let token = "s3cret-token-42";
    let s = serve(store, &["--bind", "0.0.0.0", "--token", token]);
    assert!(s.line.contains(&format!("?token={token}")), "{}", s.line);
    for target in [
        "/",
        "/api/info",
        "/api/render.png?size=64x64",
        "/api/events",
    ] {
        error_of(&get(s.addr, target), 401);
        error_of(
            &request(s.addr, target, &[("X-Stereoct-Token", "s3cret-token-43")]),
            401,
        );
    }
    let ok = request(s.addr, "/api/info", &[("X-Stereoct-Token", token)]);
    assert_eq!(ok.status, 200);
    let ok = request(
        s.addr,
        "/api/render.png?size=64x64",
        &[("Authorization", &format!("Bearer {token}"))],
    );
    assert_eq!(ok.png_size(), (64, 64));
    // The one-time URL sets the cookie and sends the browser on without the token.
    let r = get(s.addr, &format!("/?azimuth=10&token={token}"));
    assert_eq!(r.status, 303);
    assert_eq!(r.header("location"), Some("/?azimuth=10"));
    let cookie = r.header("set-cookie").unwrap();
    assert!(cookie.contains("HttpOnly"), "{cookie}");
    let pair = cookie.split(';').next().unwrap();
    assert_eq!(
        request(s.addr, "/api/info", &[("Cookie", pair)]).status,
        200
    );
    error_of(&get(s.addr, "/?token=wrong-token-000"), 401);
}

#[test]
fn a_full_queue_answers_503_and_newer_requests_supersede_queued_ones() {
    let store = sample();
    let s = serve(store, &["--queue", "1"]);
    let addr = s.addr;
    // Different views, so none is served from the cache.
    let codes: Vec<u16> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..8)
            .map(|k| {
                sc.spawn(move || {
                    get(addr, &format!("/api/render.png?size=1024x768&azimuth={k}")).status
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(codes.contains(&200), "{codes:?}");
    assert!(codes.contains(&503), "{codes:?}");
    assert!(codes.iter().all(|c| [200, 503].contains(c)), "{codes:?}");

    // One client: a long render runs, two more wait; the older of them is superseded (204,
    // no image). The first is a MIP at the largest size, which marches every ray through
    // the whole volume. The next frame starts marching as soon as the first's march ends
    // (its PNG is encoded on another thread), so the other two arrive within 40 ms: well
    // inside that march, and long after the idle server took the first.
    let s = serve(store, &[]);
    let addr = s.addr;
    let client = [("X-Stereoct-Client", "viewer-1")];
    let codes: Vec<u16> = std::thread::scope(|sc| {
        let first = sc.spawn(move || {
            request(
                addr,
                "/api/render.png?size=2048x2048&mode=mip&azimuth=1",
                &client,
            )
            .status
        });
        std::thread::sleep(Duration::from_millis(30));
        let second =
            sc.spawn(move || request(addr, "/api/render.png?size=64x64&azimuth=2", &client).status);
        std::thread::sleep(Duration::from_millis(10));
        let third =
            sc.spawn(move || request(addr, "/api/render.png?size=64x64&azimuth=3", &client).status);
        [first, second, third]
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect()
    });
    assert_eq!(codes, [200, 204, 200]);
}

#[test]
fn an_append_in_another_process_sends_a_layer_event() {
    let dir = tempfile::tempdir().unwrap();
    let store = make_store(dir.path(), 4);
    let s = serve(&store, &[]);
    let mut sock = TcpStream::connect(s.addr).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    write!(
        sock,
        "GET /api/events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let mut seen = String::new();
    let mut buf = [0u8; 4096];
    let mut read_until = |sock: &mut TcpStream, seen: &mut String, needle: &str| {
        let t0 = Instant::now();
        while !seen.contains(needle) {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no {needle}: {seen}"
            );
            let n = sock.read(&mut buf).unwrap();
            assert!(n > 0, "stream closed: {seen}");
            seen.push_str(&String::from_utf8_lossy(&buf[..n]));
        }
    };
    read_until(&mut sock, &mut seen, "event: ready");
    let before = get(s.addr, "/api/render.png?size=128x96").body;

    let out = bin()
        .arg("ingest")
        .arg(dir.path().join("build"))
        .arg("--out")
        .arg(&store)
        .args(["--append", "--layers", "5..5"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    read_until(&mut sock, &mut seen, "\"layer\":5");
    assert!(seen.contains("event: layer"), "{seen}");
    assert!(seen.contains("\"change\":\"added\""), "{seen}");
    let info = get(s.addr, "/api/info").json();
    assert_eq!(info["layers"], serde_json::json!([1, 2, 3, 4, 5]));
    // The same request now shows the new layer: not the cached image.
    let after = get(s.addr, "/api/render.png?size=128x96");
    assert_eq!(after.header("x-cache"), Some("miss"));
    assert_ne!(before, after.body);

    // Replacing a layer with other values is an event too (the same input gives the same
    // bytes, and no event).
    let out = bin()
        .arg("ingest")
        .arg(dir.path().join("build"))
        .arg("--out")
        .arg(&store)
        .args(["--append", "--layers", "2..2", "--interp", "linear"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    read_until(&mut sock, &mut seen, "\"change\":\"replaced\"");
}

#[test]
fn a_client_that_never_finishes_its_headers_is_cut_off() {
    let s = serve(sample(), &[]);
    let mut sock = TcpStream::connect(s.addr).unwrap();
    sock.write_all(b"GET /api/info HTTP/1.1\r\nHost: x\r\n")
        .unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let t0 = Instant::now();
    let mut buf = Vec::new();
    // The server closes the connection (the read ends) instead of waiting forever.
    let _ = sock.read_to_end(&mut buf);
    let waited = t0.elapsed();
    assert!(waited < Duration::from_secs(25), "{waited:?}");
    assert!(
        waited >= Duration::from_secs(5),
        "closed before the timeout: {waited:?}"
    );
    // Meanwhile others were served.
    assert_eq!(get(s.addr, "/api/info").status, 200);
}

fn chromium() -> Option<PathBuf> {
    [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
    ]
    .iter()
    .flat_map(|name| {
        std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default())
            .map(move |d| d.join(name))
            .collect::<Vec<_>>()
    })
    .find(|p| p.is_file())
}

/// Headless Chromium driven over the DevTools protocol: real input events, the page's
/// console and log collected as they come.
struct Browser {
    child: Child,
    ws: tungstenite::WebSocket<TcpStream>,
    next_id: u64,
    /// Console errors, exceptions and error log entries (failed loads, CSP refusals).
    errors: Vec<String>,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn start(width: u32, height: u32) -> Browser {
        let path = chromium()
            .expect("no chromium on PATH (apt-get install -y chromium): this test needs a browser");
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new(path)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--no-first-run",
                "--hide-scrollbars",
                "--remote-debugging-port=0",
            ])
            .arg(format!("--window-size={width},{height}"))
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stderr(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut err = BufReader::new(child.stderr.take().unwrap());
        let mut line = String::new();
        let port = loop {
            line.clear();
            assert!(err.read_line(&mut line).unwrap() > 0, "chromium ended");
            if let Some(rest) = line
                .trim()
                .strip_prefix("DevTools listening on ws://127.0.0.1:")
            {
                break rest.split('/').next().unwrap().parse::<u16>().unwrap();
            }
        };
        // Keep draining stderr so chromium never blocks on it.
        std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
        let devtools: SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
        let list = get(devtools, "/json/list").json();
        let page = list
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["type"] == "page")
            .expect("no page target");
        let url = page["webSocketDebuggerUrl"].as_str().unwrap().to_string();
        let stream = TcpStream::connect(devtools).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(120)))
            .unwrap();
        let (ws, _) = tungstenite::client(url.as_str(), stream).unwrap();
        let mut b = Browser {
            child,
            ws,
            next_id: 0,
            errors: Vec::new(),
            _profile: profile,
        };
        for m in ["Runtime.enable", "Log.enable", "Page.enable"] {
            b.call(m, serde_json::json!({}));
        }
        b
    }

    fn note(&mut self, ev: &serde_json::Value) {
        let p = &ev["params"];
        match ev["method"].as_str() {
            Some("Runtime.consoleAPICalled") if p["type"] == "error" => {
                self.errors.push(format!("console.error: {}", p["args"]));
            }
            Some("Runtime.exceptionThrown") => {
                self.errors
                    .push(format!("exception: {}", p["exceptionDetails"]));
            }
            Some("Log.entryAdded") if p["entry"]["level"] == "error" => {
                self.errors.push(format!("log: {}", p["entry"]["text"]));
            }
            _ => {}
        }
    }

    fn call(&mut self, method: &str, params: serde_json::Value) -> serde_json::Value {
        self.next_id += 1;
        let id = self.next_id;
        let msg = serde_json::json!({"id": id, "method": method, "params": params});
        self.ws
            .send(tungstenite::Message::text(msg.to_string()))
            .unwrap();
        loop {
            let m = self.ws.read().unwrap();
            let Ok(text) = m.to_text() else { continue };
            let v: serde_json::Value = serde_json::from_str(text).unwrap();
            if v["id"] == id {
                assert!(v.get("error").is_none(), "{method}: {v}");
                return v["result"].clone();
            }
            self.note(&v);
        }
    }

    fn eval(&mut self, expr: &str) -> serde_json::Value {
        let r = self.call(
            "Runtime.evaluate",
            serde_json::json!({"expression": expr, "returnByValue": true, "awaitPromise": true}),
        );
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {r}");
        r["result"]["value"].clone()
    }

    /// Waits (real time) until `expr` is true.
    fn until(&mut self, expr: &str, what: &str) {
        let t0 = Instant::now();
        // Before the page's script ran, its names do not exist yet: not true, not an error.
        let guarded =
            format!("(() => {{ try {{ return {expr}; }} catch (e) {{ return false; }} }})()");
        while self.eval(&guarded) != serde_json::json!(true) {
            assert!(
                t0.elapsed() < Duration::from_secs(90),
                "timed out waiting for {what}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn mouse(&mut self, kind: &str, x: f64, y: f64, buttons: u32) {
        self.call(
            "Input.dispatchMouseEvent",
            serde_json::json!({"type": kind, "x": x, "y": y, "button": if kind == "mouseMoved" && buttons == 0 { "none" } else { "left" }, "buttons": buttons, "clickCount": 1}),
        );
    }

    fn key(&mut self, key: &str, code: u32) {
        for kind in ["rawKeyDown", "keyUp"] {
            self.call(
                "Input.dispatchKeyEvent",
                serde_json::json!({"type": kind, "key": key, "code": key, "windowsVirtualKeyCode": code}),
            );
        }
    }

    fn center(&mut self, id: &str) -> (f64, f64) {
        self.center_of(&format!("#{id}"))
    }

    /// The middle of the first element `selector` matches, scrolled into view.
    fn center_of(&mut self, selector: &str) -> (f64, f64) {
        let r = self.eval(&format!(
            "(() => {{ const e = document.querySelector('{selector}'); e.scrollIntoView({{block: 'center'}}); const r = e.getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; }})()"
        ));
        (r[0].as_f64().unwrap(), r[1].as_f64().unwrap())
    }
}

/// A reviewer's session in headless Chromium: the page loads, a mouse drag orbits the view
/// (half-size frames during the drag, the full size after), the layer slider (keyboard)
/// changes the maps, a hover reads values, an `ingest --append` in another process updates
/// the page, and the console stays clean. Runs only when asked for
/// (`STEREOCT_REQUIRE_CHROMIUM=1 bash tests/run.sh`), and then fails without a browser.
/// `STEREOCT_SERVE_SCREENSHOT=FILE` keeps a screenshot of the page.
#[test]
#[ignore = "needs chromium: STEREOCT_REQUIRE_CHROMIUM=1 bash tests/run.sh runs it"]
fn serve_page_drags_and_steps_layers_in_headless_chromium() {
    let dir = tempfile::tempdir().unwrap();
    let store = make_store(dir.path(), 5);
    let s = serve(&store, &[]);
    let mut b = Browser::start(1280, 900);
    b.call(
        "Page.navigate",
        serde_json::json!({"url": format!("http://{}/?azimuth=-60&elevation=35&layer=5", s.addr)}),
    );
    b.until(
        "document.body.dataset.loaded === '1' && probe.viewBytes !== '' && Object.keys(probe.mapBytes).length === 4",
        "the first images",
    );
    let v0 = b.eval("probe.viewBytes");
    let m0 = b.eval("probe.mapBytes.thickness");
    assert_trends(&mut b, s.addr, 5);
    assert_eq!(
        b.eval("document.getElementById('view').alt.startsWith('Volume render')"),
        true
    );

    // Drag across the view.
    let (x, y) = b.center("stage");
    b.mouse("mousePressed", x, y, 1);
    for k in 1..=8 {
        b.mouse(
            "mouseMoved",
            x + 15.0 * f64::from(k),
            y + 4.0 * f64::from(k),
            1,
        );
        std::thread::sleep(Duration::from_millis(80));
    }
    b.mouse("mouseReleased", x + 120.0, y + 32.0, 0);
    b.until(
        &format!("probe.viewBytes !== {v0} && viewSeq === shownSeq"),
        "the view after the drag",
    );
    assert_ne!(b.eval("st.azimuth"), serde_json::json!(-60));
    assert!(
        b.eval("probe.small").as_u64().unwrap() >= 1,
        "no drag frame shown"
    );
    assert_eq!(
        b.eval("document.getElementById('view').naturalWidth === Number(st.size.split('x')[0])"),
        true,
        "the view after the drag is not full size"
    );
    assert_eq!(b.eval("location.search.includes('azimuth=-60.0')"), false);

    // The layer slider, from the keyboard.
    b.eval("document.getElementById('layer').focus()");
    b.key("ArrowLeft", 37);
    b.until(
        &format!("st.layer === 4 && probe.mapBytes.thickness !== {m0}"),
        "the maps of layer 4",
    );
    assert_eq!(b.eval("location.search.includes('layer=4')"), true);

    // Hover over the middle of the thickness map's plot area.
    let (mx, my) = b.center("map_thickness");
    b.mouse("mouseMoved", mx, my, 0);
    b.until(
        "document.getElementById('readout').textContent.startsWith('layer 4 at')",
        "the hover read-out",
    );
    let readout = b.eval("document.getElementById('readout').textContent");
    assert!(
        readout.as_str().unwrap().contains(" um") || readout.as_str().unwrap().contains("no data"),
        "{readout}"
    );

    // An anomaly's entry centres the camera on it, its layer on top; "Whole build" undoes it.
    b.until(
        "document.querySelector('#anomalies button') !== null",
        "the anomaly list",
    );
    let before = b.eval("probe.viewBytes");
    // The most local anomaly (a streak spans the platform: the whole-build zoom fits it).
    let list = get(s.addr, "/api/anomalies").json()["anomalies"].clone();
    let width = |a: &serde_json::Value| {
        let b: Vec<f64> = a["bbox_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        (b[1] - b[0]).max(b[3] - b[2])
    };
    let (k, an) = list
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .min_by(|a, b| width(a.1).total_cmp(&width(b.1)))
        .unwrap();
    let (ax, ay) = b.center_of(&format!("#anomalies li:nth-child({}) button", k + 1));
    b.mouse("mousePressed", ax, ay, 1);
    b.mouse("mouseReleased", ax, ay, 0);
    b.until(
        &format!("location.search.includes('target_mm=') && probe.viewBytes !== {before} && viewSeq === shownSeq"),
        "the view centred on the anomaly",
    );
    let target = b.eval("st.target_mm.split(',').map(Number)");
    assert!((target[0].as_f64().unwrap() - an["x_mm"].as_f64().unwrap()).abs() < 1e-3);
    assert!((target[1].as_f64().unwrap() - an["y_mm"].as_f64().unwrap()).abs() < 1e-3);
    assert_eq!(
        b.eval("st.layers.split('..')[1]"),
        serde_json::json!(an["first_layer"].to_string())
    );
    // Zoomed so the anomaly and 8 mm around it fill the view.
    let info = get(s.addr, "/api/info").json();
    let extent =
        |k: usize| info["grid"][k].as_f64().unwrap() * info["spacing_mm"][k].as_f64().unwrap();
    let bb: Vec<f64> = an["bbox_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let want = (extent(2) / (bb[1] - bb[0] + 16.0))
        .min(extent(1) / (bb[3] - bb[2] + 16.0))
        .clamp(1.0, 20.0);
    assert!(want > 1.5, "the test build has no local anomaly: {list}");
    let zoom = b.eval("st.zoom").as_f64().unwrap();
    assert!((zoom - want).abs() < 1e-6, "zoom {zoom}, want {want}");
    let (wx, wy) = b.center("whole");
    b.mouse("mousePressed", wx, wy, 1);
    b.mouse("mouseReleased", wx, wy, 0);
    b.until(
        "!location.search.includes('target_mm=') && !location.search.includes('layers=') && viewSeq === shownSeq",
        "the whole build again",
    );

    // Another process appends a layer: the page hears of it and shows it.
    let v1 = b.eval("probe.viewBytes");
    let out = bin()
        .arg("ingest")
        .arg(dir.path().join("build"))
        .arg("--out")
        .arg(&store)
        .args(["--append", "--layers", "6..6"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    b.until(
        &format!(
            "document.getElementById('layer').max === '6' && (document.body.dataset.lastEvent || '').includes('\"layer\":6') && probe.viewBytes !== {v1}"
        ),
        "the page to show layer 6",
    );

    assert_trends(&mut b, s.addr, 6);

    if let Ok(keep) = std::env::var("STEREOCT_SERVE_SCREENSHOT") {
        use base64::Engine as _;
        b.eval("window.scrollTo(0, 0)");
        let shot = b.call(
            "Page.captureScreenshot",
            serde_json::json!({"format": "png"}),
        );
        let png = base64::engine::general_purpose::STANDARD
            .decode(shot["data"].as_str().unwrap())
            .unwrap();
        std::fs::write(keep, png).unwrap();
    }
    // Drain what came in last, then check the console.
    b.eval("1");
    assert!(b.errors.is_empty(), "{:#?}", b.errors);
}

/// The page's four trend plots hold the part means of T, D, F and H per layer, as
/// `/api/stats` gives them, once for each of `layers` layers.
fn assert_trends(b: &mut Browser, addr: SocketAddr, layers: usize) {
    b.until(
        &format!(
            "['trend_t','trend_d','trend_f','trend_h'].every((id) => (document.getElementById(id).dataset.values || '').split(',').length === {layers})"
        ),
        "the trend plots",
    );
    let stats = get(addr, "/api/stats").json();
    let rows = stats["layers"].as_array().unwrap();
    for (id, metric) in [
        ("trend_t", "thickness"),
        ("trend_d", "densification"),
        ("trend_f", "fused_thickness"),
        ("trend_h", "height_part"),
    ] {
        let shown = b.eval(&format!("document.getElementById('{id}').dataset.values"));
        let shown: Vec<f64> = shown
            .as_str()
            .unwrap()
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect();
        let want: Vec<f64> = rows
            .iter()
            .map(|r| {
                let m = if metric == "height_part" {
                    &r[metric]["mean"]
                } else {
                    &r[metric]["part"]["mean"]
                };
                m.as_f64().unwrap()
            })
            .collect();
        assert_eq!(shown.len(), want.len(), "{id}");
        for (s, w) in shown.iter().zip(&want) {
            assert!(
                (s - w).abs() < 1e-3,
                "{id}: shown {shown:?}, stats {want:?}"
            );
        }
    }
    assert_eq!(
        b.eval("document.querySelectorAll('#trend_h polyline').length"),
        2,
        "the height trend has no nominal line"
    );
}

/// `stereoct bench --serve` runs real clients against a real server and prints the table.
#[test]
fn the_serve_benchmark_prints_its_table() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .args([
            "bench",
            "--serve",
            "--layers",
            "2",
            "--runs",
            "2",
            "--clients",
            "3",
        ])
        .args(["--frame-size", "64x48", "--backend", "cpu", "--dir"])
        .arg(dir.path())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let row = |name: &str| -> Vec<f64> {
        let line = text
            .lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_else(|| panic!("no row \"{name}\" in:\n{text}"));
        line[name.len()..]
            .split_whitespace()
            .filter_map(|v| v.parse().ok())
            .collect()
    };
    // Two rounds: 10 lone frames each, and 3 clients x 4 frames each.
    for name in ["1 client, 20 frames", "3 clients x 8 frames"] {
        let v = row(name);
        assert_eq!(v.len(), 4, "{name}: {v:?}");
        assert!(
            v[0] > 0.0 && v.windows(2).all(|w| w[0] <= w[1]),
            "{name}: {v:?}"
        );
    }
    assert!(text.contains("64 x 48 frames"), "{text}");
    assert!(row("server peak RSS")[0] > 1.0, "{text}");
}
