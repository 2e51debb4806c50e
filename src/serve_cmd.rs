//! `stereoct serve`: the browser viewer (the server itself is the stereoct-server crate).

use std::net::IpAddr;
use std::path::PathBuf;

use stereoct_server::{ServeError, ServeOptions};

use crate::render_cmd::{BackendArg, parse_size};
use crate::{CmdResult, Failure};

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// The store (written by `stereoct ingest` or `stereoct watch`)
    store: PathBuf,
    /// Address to listen on; anything but a loopback address needs --token
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// Port (0 picks a free one; the address is printed)
    #[arg(long, default_value_t = 8470)]
    port: u16,
    /// Secret every request must carry (header X-Stereoct-Token, or the cookie the printed
    /// one-time URL sets)
    #[arg(long)]
    token: Option<String>,
    /// Largest image a request may ask for
    #[arg(long, value_parser = parse_size, default_value = "2048x2048")]
    max_size: [u32; 2],
    #[arg(long, value_enum, default_value_t = BackendArg::Auto)]
    backend: BackendArg,
    /// Renders waiting at most; more get 503 (busy)
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=4096))]
    queue: u32,
    /// Open the page in the default browser
    #[arg(long)]
    open: bool,
}

pub fn run_serve(a: &ServeArgs) -> CmdResult {
    let mut o = ServeOptions::new(a.store.clone());
    o.bind = a.bind;
    o.port = a.port;
    o.token = a.token.clone();
    o.max_size = a.max_size;
    o.backend = a.backend.backend();
    o.queue = a.queue as usize;
    // Say what the store holds before binding, as the other readers do.
    drop(crate::open_store(&a.store)?);
    let open = a.open;
    let token = a.token.clone();
    stereoct_server::serve(o, |addr, backend| {
        let url = match &token {
            Some(t) => format!("http://{addr}/?token={t}"),
            None => format!("http://{addr}/"),
        };
        // The first line of stdout is the address (scripts and tests read it).
        println!("serving {} at {url} ({backend})", a.store.display());
        if open {
            open_browser(&url);
        }
    })
    .map_err(|e| match e {
        ServeError::Usage(m) => Failure::Usage(m),
        other => Failure::Runtime(other.into()),
    })
}

fn open_browser(url: &str) {
    let opener = if cfg!(target_os = "macos") {
        "open"
    } else if cfg!(windows) {
        "explorer"
    } else {
        "xdg-open"
    };
    if let Err(e) = std::process::Command::new(opener).arg(url).spawn() {
        eprintln!("warning: cannot open a browser ({opener}: {e}); open {url}");
    }
}

/// `stereoct bench --serve`: a `--layers` synthetic build, `stereoct serve` on it in its own
/// process (so its peak RSS is the server's alone), and real HTTP clients on 127.0.0.1.
pub fn bench(
    dir: &std::path::Path,
    layers: u32,
    rounds: u32,
    clients: u32,
    size: [u32; 2],
    backend: BackendArg,
) -> CmdResult {
    use std::io::BufRead as _;
    use stereoct_ingest::pipeline::{self, IngestOptions};
    use stereoct_ingest::synth::{self, SurfaceFormat, SynthParams};
    use stereoct_server::bench::{self, LoadParams};

    let build = dir.join("serve-build");
    let store = dir.join("serve.zarr");
    let params = SynthParams {
        layers,
        surfaces: SurfaceFormat::Tiff,
        images: false,
        ..SynthParams::default()
    };
    synth::synth(&build, &params, &|| {})?;
    let mut o = IngestOptions::new(store.clone());
    o.force = true;
    pipeline::ingest(&build, &o, &|| {})?;

    let exe = std::env::current_exe().map_err(|e| anyhow::anyhow!("cannot find stereoct: {e}"))?;
    let backend_name = format!("{backend:?}").to_lowercase();
    let mut child = std::process::Command::new(exe)
        .arg("serve")
        .arg(&store)
        .args(["--port", "0", "--backend", &backend_name, "--queue", "256"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start stereoct serve: {e}"))?;
    // Whatever happens below, the server goes with the benchmark.
    struct Kill(std::process::Child);
    impl Drop for Kill {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let stdout = child.stdout.take();
    let child = Kill(child);
    let mut line = String::new();
    if let Some(out) = stdout {
        std::io::BufReader::new(out)
            .read_line(&mut line)
            .map_err(|e| anyhow::anyhow!("reading stereoct serve's address: {e}"))?;
    }
    let addr: std::net::SocketAddr = line
        .split("http://")
        .nth(1)
        .and_then(|r| r.split('/').next())
        .and_then(|a| a.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("stereoct serve did not print its address: {line:?}"))?;
    let p = LoadParams {
        size,
        single: 10,
        clients: clients as usize,
        per_client: 4,
        rounds: rounds as usize,
    };
    let times = bench::run(addr, &p).map_err(|e| anyhow::anyhow!(e))?;
    let rss = crate::bench_cmd::peak_rss_mb_of(&child.0.id().to_string());
    println!(
        "serve benchmark: {layers} layers, {} x {} frames, each a new azimuth, {rounds} rounds interleaved; {}",
        size[0],
        size[1],
        line.trim()
    );
    println!(
        "{:<34} {:>7} {:>7} {:>7} {:>7}",
        "case (ms, end to end)", "min", "p50", "p95", "max"
    );
    for (name, ms) in [
        (
            format!("1 client, {} frames", times.single_ms.len()),
            &times.single_ms,
        ),
        (
            format!("{clients} clients x {} frames", p.per_client * p.rounds),
            &times.many_ms,
        ),
    ] {
        let [lo, p50, p95, hi] = bench::spread(ms);
        println!("{name:<34} {lo:>7.0} {p50:>7.0} {p95:>7.0} {hi:>7.0}");
    }
    match rss {
        Some(mb) => println!("server peak RSS {mb:.0} MB"),
        None => println!("server peak RSS: not reported by this OS"),
    }
    Ok(())
}
