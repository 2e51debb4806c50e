//! The routes: the page and the read-only JSON and PNG endpoints. Errors are JSON
//! `{"error": message, "status": code}`.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::Arc;

use axum::Router;
use axum::extract::{RawQuery, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use futures_util::stream::{self, Stream};
use serde_json::{Value, json};
use stereoct_engine::analysis::{detect, info, stats};
use stereoct_engine::figures::maps::{self, MapOptions};
use stereoct_engine::figures::png;
use stereoct_engine::render::query::Overrides;
use stereoct_ingest::Manifest;
use stereoct_ingest::store::{Channel, NodeRect, Store};

use crate::cache::Entry;
use crate::worker::Refusal;
use crate::{App, Snapshot};

const PAGE: &str = include_str!("page.html");
const TOKEN_COOKIE: &str = "stereoct_token";

/// A refused request.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    message: String,
}

impl ApiError {
    fn new(status: StatusCode, message: impl Into<String>) -> ApiError {
        ApiError {
            status,
            message: message.into(),
        }
    }
    fn bad(message: impl Into<String>) -> ApiError {
        ApiError::new(StatusCode::BAD_REQUEST, message)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = json!({"error": self.message, "status": self.status.as_u16()});
        (
            self.status,
            [(header::CONTENT_TYPE, "application/json")],
            body.to_string(),
        )
            .into_response()
    }
}

type ApiResult = Result<Response, ApiError>;

pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/api/info", get(info_json))
        .route("/api/render.png", get(render_png))
        .route("/api/map.png", get(map_png))
        .route("/api/value", get(value))
        .route("/api/anomalies", get(anomalies))
        .route("/api/stats", get(stats_json))
        .route("/api/events", get(events))
        .fallback(not_found)
        .layer(middleware::from_fn_with_state(app.clone(), guard))
        .with_state(app)
}

async fn not_found() -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "no such page")
}

/// Byte-wise comparison whose time does not depend on where the first difference is.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
}

fn sent_token(headers: &HeaderMap) -> Option<&str> {
    let h = |name: &str| headers.get(name).and_then(|v| v.to_str().ok());
    if let Some(t) = h("x-stereoct-token") {
        return Some(t);
    }
    if let Some(t) = h("authorization").and_then(|v| v.strip_prefix("Bearer ")) {
        return Some(t);
    }
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|c| c.trim().strip_prefix("stereoct_token="))
}

/// Limits and the token, before any route: long queries 414, a missing or wrong token 401
/// (the page's one-time URL `/?token=T` sets the cookie and drops the token from the
/// address), and a time limit on everything but the event stream.
async fn guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let query = req.uri().query().unwrap_or("");
    if query.len() > app.max_query {
        return ApiError::new(
            StatusCode::URI_TOO_LONG,
            format!(
                "the query string is {} bytes; at most {} are accepted",
                query.len(),
                app.max_query
            ),
        )
        .into_response();
    }
    if let Some(token) = &app.token {
        let path = req.uri().path();
        let from_url = (path == "/")
            .then(|| {
                form_urlencoded::parse(query.as_bytes())
                    .find(|(k, _)| k == "token")
                    .map(|(_, v)| v.into_owned())
            })
            .flatten();
        if let Some(t) = from_url {
            if !same(&t, token) {
                return ApiError::new(StatusCode::UNAUTHORIZED, "wrong token").into_response();
            }
            let rest: String = form_urlencoded::Serializer::new(String::new())
                .extend_pairs(
                    form_urlencoded::parse(query.as_bytes()).filter(|(k, _)| k != "token"),
                )
                .finish();
            let to = if rest.is_empty() {
                "/".to_string()
            } else {
                format!("/?{rest}")
            };
            let cookie = format!("{TOKEN_COOKIE}={t}; HttpOnly; SameSite=Strict; Path=/");
            return (
                StatusCode::SEE_OTHER,
                [(header::LOCATION, to), (header::SET_COOKIE, cookie)],
            )
                .into_response();
        }
        if !sent_token(req.headers()).is_some_and(|t| same(t, token)) {
            return ApiError::new(
                StatusCode::UNAUTHORIZED,
                "this server needs its token: open the URL it printed, or send the \
                 X-Stereoct-Token header",
            )
            .into_response();
        }
    }
    if req.uri().path() == "/api/events" {
        return next.run(req).await;
    }
    match tokio::time::timeout(app.request_timeout, next.run(req)).await {
        Ok(r) => r,
        Err(_) => {
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "the request timed out").into_response()
        }
    }
}

async fn page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; \
                 script-src 'self' 'unsafe-inline'",
            ),
        ],
        PAGE,
    )
        .into_response()
}

/// The query's keys and values; every key must be in `allowed` and appear once.
fn params(q: Option<&str>, allowed: &[&str]) -> Result<BTreeMap<String, String>, ApiError> {
    let mut out = BTreeMap::new();
    for (k, v) in form_urlencoded::parse(q.unwrap_or("").as_bytes()) {
        if !allowed.contains(&k.as_ref()) {
            return Err(ApiError::bad(format!(
                "unknown key \"{k}\"; keys: {}",
                allowed.join(", ")
            )));
        }
        if out.insert(k.to_string(), v.to_string()).is_some() {
            return Err(ApiError::bad(format!("key \"{k}\" is given twice")));
        }
    }
    Ok(out)
}

fn number<T: std::str::FromStr>(p: &BTreeMap<String, String>, key: &str) -> Result<T, ApiError> {
    let v = p
        .get(key)
        .ok_or_else(|| ApiError::bad(format!("{key} is required")))?;
    v.parse::<T>()
        .map_err(|_| ApiError::bad(format!("{key}: expected a number, got \"{v}\"")))
}

fn finite(p: &BTreeMap<String, String>, key: &str) -> Result<f64, ApiError> {
    let v: f64 = number(p, key)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ApiError::bad(format!("{key} must be finite")))
    }
}

/// The layer the query names, which must be in the store (404 when it is not).
fn layer_of(snap: &Snapshot, p: &BTreeMap<String, String>) -> Result<u32, ApiError> {
    let layer: u32 = number(p, "layer")?;
    if !snap.store.layers().contains(&layer) {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!(
                "layer {layer} is not in the store (it has {})",
                stereoct_ingest::store::describe_layers(snap.store.layers())
            ),
        ));
    }
    Ok(layer)
}

fn json_response(v: &Value) -> Response {
    (
        [
            (header::CONTENT_TYPE, "application/json"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        v.to_string(),
    )
        .into_response()
}

/// The cached image under `key`, as a response marked as a hit.
fn cached_png(app: &App, key: &str) -> Option<Response> {
    let mut cache = app.cache.lock().unwrap_or_else(|e| e.into_inner());
    cache.get(key).map(|e| png_response(&e, "hit"))
}

fn png_response(e: &Entry, cache: &str) -> Response {
    let mut r = (
        [
            (header::CONTENT_TYPE, "image/png".to_string()),
            (header::CACHE_CONTROL, "no-store".to_string()),
            (
                header::HeaderName::from_static("x-cache"),
                cache.to_string(),
            ),
        ],
        e.png.as_ref().clone(),
    )
        .into_response();
    for (k, v) in &e.headers {
        if let Ok(v) = HeaderValue::from_str(v) {
            r.headers_mut().insert(*k, v);
        }
    }
    r
}

/// Runs store work on the blocking pool.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("worker failed: {e}"),
        )
    })?
}

fn store_error(e: impl std::fmt::Display) -> ApiError {
    ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())
}

async fn info_json(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> ApiResult {
    params(q.as_deref(), &[])?;
    let snap = app.snapshot();
    let backend = app.backend.clone();
    let mut v = blocking(move || Ok(info::info_json(&snap.store))).await?;
    v["server"] = json!({"backend": backend, "max_size": app.max_size});
    Ok(json_response(&v))
}

async fn render_png(
    State(app): State<Arc<App>>,
    headers: HeaderMap,
    RawQuery(q): RawQuery,
) -> ApiResult {
    let o = Overrides::from_query(q.as_deref().unwrap_or(""), &[])
        .map_err(|e| ApiError::bad(e.to_string()))?;
    let spec = o.spec(None).map_err(|e| ApiError::bad(e.to_string()))?;
    let [w, h] = spec.size;
    let [mw, mh] = app.max_size;
    if w > mw || h > mh {
        return Err(ApiError::bad(format!(
            "size {w}x{h} is over this server's --max-size {mw}x{mh}"
        )));
    }
    let snap = app.snapshot();
    let spec_json = serde_json::to_string(&spec).map_err(store_error)?;
    let key = format!("render|{}|{spec_json}", snap.generation);
    if let Some(hit) = cached_png(&app, &key) {
        return Ok(hit);
    }
    // A client names itself so its newer requests supersede its queued older ones.
    let client = headers
        .get("x-stereoct-client")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 64)
        .map(str::to_string);
    let generation = snap.generation;
    let rx = app.renders.submit(snap, spec, client).map_err(refused)?;
    let done = match rx.await {
        // No image and no error: the client asked for a newer view meanwhile.
        Ok(Err(Refusal::Superseded)) => {
            return Ok((StatusCode::NO_CONTENT, [("x-superseded", "1")]).into_response());
        }
        Ok(r) => r.map_err(refused)?,
        Err(_) => return Err(refused(Refusal::Failed("the render thread stopped".into()))),
    };
    let entry = Entry {
        png: Arc::new(done.png),
        headers: vec![
            ("x-render-ms", format!("{:.1}", done.render_ms)),
            ("x-store-generation", generation.to_string()),
        ],
    };
    app.cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .put(key, entry.clone());
    Ok(png_response(&entry, "miss"))
}

fn refused(r: Refusal) -> ApiError {
    match r {
        Refusal::Busy => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "the render queue is full; try again",
        ),
        Refusal::Superseded => ApiError::new(
            StatusCode::CONFLICT,
            "superseded by a newer request of the same client",
        ),
        Refusal::Spec(m) => ApiError::bad(m),
        Refusal::Failed(m) => ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, m),
    }
}

fn map_channel(name: &str) -> Result<Channel, ApiError> {
    match Channel::parse(name) {
        Some(c) if c != Channel::Geometry => Ok(c),
        _ => Err(ApiError::bad(format!(
            "unknown channel \"{name}\"; channels: unfused, fused, thickness, densification, \
             fused_thickness, height"
        ))),
    }
}

async fn map_png(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> ApiResult {
    let p = params(q.as_deref(), &["layer", "channel", "width"])?;
    let snap = app.snapshot();
    let layer = layer_of(&snap, &p)?;
    let channel = map_channel(p.get("channel").map_or("unfused", String::as_str))?;
    let width: u32 = match p.get("width") {
        Some(_) => number(&p, "width")?,
        None => 560,
    };
    if !(320..=app.max_size[0].max(320)).contains(&width) {
        return Err(ApiError::bad(format!(
            "width {width} must be 320-{}",
            app.max_size[0].max(320)
        )));
    }
    let key = format!("map|{}|{layer}|{}|{width}", snap.generation, channel.name());
    if let Some(hit) = cached_png(&app, &key) {
        return Ok(hit);
    }
    let entry = blocking(move || {
        let store = &snap.store;
        let manifest: Option<Manifest> =
            serde_json::from_value(store.header().manifest.clone()).ok();
        let map = store.read_map(channel, layer).map_err(store_error)?;
        let grid = store.header().grid;
        let mut opts = MapOptions::for_channel(channel, layer, manifest.as_ref());
        opts.width = width;
        let img = maps::render_map(&map, &grid, &opts);
        let png = png::encode_rgba(img.width, img.height, &img.rgba).map_err(store_error)?;
        let s = grid.spacing_mm;
        let (x0, x1) = (grid.x_mm(0) - s / 2.0, grid.x_mm(grid.nx - 1) + s / 2.0);
        let (y0, y1) = (grid.y_mm(0) - s / 2.0, grid.y_mm(grid.ny - 1) + s / 2.0);
        let r = img.plot;
        Ok(Entry {
            png: Arc::new(png),
            headers: vec![
                // Where the map is in the image and what it covers, for hover read-outs.
                (
                    "x-map-plot-px",
                    format!("{},{},{},{}", r.x0, r.y0, r.x1, r.y1),
                ),
                ("x-map-extent-mm", format!("{x0},{x1},{y0},{y1}")),
                (
                    "x-map-range-um",
                    format!("{},{}", img.range_um[0], img.range_um[1]),
                ),
            ],
        })
    })
    .await?;
    app.cache
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .put(key, entry.clone());
    Ok(png_response(&entry, "miss"))
}

async fn value(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> ApiResult {
    let p = params(q.as_deref(), &["layer", "x_mm", "y_mm"])?;
    let snap = app.snapshot();
    let layer = layer_of(&snap, &p)?;
    let (x, y) = (finite(&p, "x_mm")?, finite(&p, "y_mm")?);
    let grid = snap.store.header().grid;
    let s = grid.spacing_mm;
    let node = |v: f64, o: f64, n: usize| {
        let k = ((v - o) / s).round();
        (k >= 0.0 && k < n as f64).then_some(k as usize)
    };
    let (Some(i), Some(j)) = (
        node(x, grid.origin_mm[0], grid.nx),
        node(y, grid.origin_mm[1], grid.ny),
    ) else {
        return Err(ApiError::bad(format!(
            "({x}, {y}) mm is outside the grid: x {:.2}..{:.2}, y {:.2}..{:.2} mm",
            grid.x_mm(0),
            grid.x_mm(grid.nx - 1),
            grid.y_mm(0),
            grid.y_mm(grid.ny - 1)
        )));
    };
    let v = blocking(move || {
        let store = &snap.store;
        // The one node: only its tile of each channel is decoded.
        let at = NodeRect {
            i0: i,
            i1: i + 1,
            j0: j,
            j1: j + 1,
        };
        let mut values = serde_json::Map::new();
        for c in Channel::FLOAT {
            let m = store
                .read_map_region(c, layer, 0, at)
                .map_err(store_error)?;
            let z = m.data.first().copied().unwrap_or(f32::NAN);
            values.insert(
                c.name().to_string(),
                json!(z.is_finite().then(|| (f64::from(z) * 1e6).round() / 1e3)),
            );
        }
        let g = store
            .read_geometry_region(layer, 0, at)
            .map_err(store_error)?;
        let part = g.data.first().is_some_and(|&m| m > 0);
        Ok(json!({
            "layer": layer,
            "x_mm": x,
            "y_mm": y,
            "node": [i, j],
            "node_mm": [grid.x_mm(i), grid.y_mm(j)],
            "values_um": values,
            "geometry": if part { "part" } else { "powder" },
        }))
    })
    .await?;
    Ok(json_response(&v))
}

/// Statistics and detections of one generation of the store, computed once.
#[derive(Default)]
pub struct Derived {
    stats: Option<(u64, Arc<Value>)>,
    anomalies: Option<(u64, Arc<Value>)>,
}

/// Which cached whole-store value a [`derived`] call reads and fills.
type Slot = fn(&mut Derived) -> &mut Option<(u64, Arc<Value>)>;

/// A JSON value derived from the whole store, computed once per store generation (on a
/// blocking thread) and then served from the cache.
async fn derived(
    app: Arc<App>,
    slot: Slot,
    compute: fn(&Store) -> Result<Value, ApiError>,
) -> ApiResult {
    let snap = app.snapshot();
    let v = blocking(move || {
        let mut d = app.derived.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((g, v)) = slot(&mut d)
            && *g == snap.generation
        {
            return Ok(v.clone());
        }
        let v = Arc::new(compute(&snap.store)?);
        *slot(&mut d) = Some((snap.generation, v.clone()));
        Ok(v)
    })
    .await?;
    Ok(json_response(&v))
}

async fn stats_json(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> ApiResult {
    params(q.as_deref(), &[])?;
    derived(
        app,
        |d| &mut d.stats,
        |store| {
            let st = stats::compute(store, &|_| {}).map_err(store_error)?;
            serde_json::to_value(&st).map_err(store_error)
        },
    )
    .await
}

async fn anomalies(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> ApiResult {
    params(q.as_deref(), &[])?;
    derived(
        app,
        |d| &mut d.anomalies,
        |store| {
            let det = detect::detect(store, &detect::DetectParams::default(), &|_| {})
                .map_err(store_error)?;
            let list: Vec<Value> = det
                .anomalies
                .iter()
                .map(|a| {
                    let mut v = serde_json::to_value(a).unwrap_or(Value::Null);
                    v["kind_name"] = json!(a.kind.name());
                    v["description"] = json!(a.kind.describe());
                    v["layer_text"] = json!(a.layer_text());
                    v
                })
                .collect();
            Ok(json!({
                "spread_axis": det.spread_axis,
                "layers": det.layers,
                "anomalies": list,
            }))
        },
    )
    .await
}

/// `layer` events (a layer added or replaced); a `ready` event first, so a client knows it
/// is subscribed before it starts anything that writes the store.
async fn events(
    State(app): State<Arc<App>>,
    RawQuery(q): RawQuery,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    params(q.as_deref(), &[])?;
    let rx = app.events.subscribe();
    let generation = app.snapshot().generation;
    let ready = Event::default()
        .event("ready")
        .data(json!({"generation": generation}).to_string());
    let layers = stream::unfold(rx, |mut rx| async move {
        let data = match rx.recv().await {
            Ok(data) => data,
            // A slow reader missed events: tell it to reload everything.
            Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => "{\"lagged\":true}".into(),
            Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
        };
        Some((Ok(Event::default().event("layer").data(data)), rx))
    });
    let all = futures_util::StreamExt::chain(stream::once(async move { Ok(ready) }), layers);
    Ok(Sse::new(all).keep_alive(KeepAlive::default()))
}
