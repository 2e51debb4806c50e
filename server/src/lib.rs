//! stereoct-server: `stereoct serve`, a browser viewer of one store.
//!
//! One process holds the store open read-only, the render backend warm and the last volume
//! resident; every image it sends is made by the engine exactly as `stereoct render` makes
//! it. The async runtime (tokio, axum) lives in this crate only, so the other commands do
//! not carry it. Render work runs on one dedicated thread fed by a bounded queue; store reads
//! run on tokio's blocking pool. No request path or parameter ever names a file.

mod api;
pub mod bench;
mod cache;
mod follow;
mod worker;

use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use stereoct_engine::render::{Backend, Marcher, RenderError};
use stereoct_ingest::store::{Store, StoreError};
use tokio::sync::broadcast;

/// How `stereoct serve` runs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    pub store: PathBuf,
    pub bind: IpAddr,
    /// 0 picks a free port (printed when listening).
    pub port: u16,
    /// Required when `bind` is not a loopback address; checked on every request when set.
    pub token: Option<String>,
    /// The largest image a request may ask for, width and height.
    pub max_size: [u32; 2],
    pub backend: Backend,
    /// Renders waiting at most; a request beyond them gets 503.
    pub queue: usize,
    /// Bytes of encoded images kept for identical requests.
    pub cache_bytes: usize,
    /// How often the store is looked at for new or replaced layers.
    pub poll: Duration,
    /// A client must send its request headers within this.
    pub header_timeout: Duration,
    /// A request must be answered within this (event streams excepted).
    pub request_timeout: Duration,
    /// Open connections at most; more are closed at once.
    pub max_connections: usize,
    /// Longest query string accepted (414 beyond).
    pub max_query: usize,
}

impl ServeOptions {
    pub fn new(store: PathBuf) -> ServeOptions {
        ServeOptions {
            store,
            bind: IpAddr::from([127, 0, 0, 1]),
            port: 8470,
            token: None,
            max_size: [2048, 2048],
            backend: Backend::Auto,
            queue: 32,
            cache_bytes: 64 << 20,
            poll: Duration::from_millis(500),
            header_timeout: Duration::from_secs(10),
            request_timeout: Duration::from_secs(60),
            max_connections: 256,
            max_query: 2048,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The options ask for something refused (another address without a token, ...).
    #[error("{0}")]
    Usage(String),
    /// The store cannot be opened.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The render backend cannot be opened.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// The address cannot be bound, or the runtime cannot start.
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
}

/// The store as one generation of it: replaced whole when layers are added or rewritten.
pub(crate) struct Snapshot {
    pub store: Store,
    pub generation: u64,
}

/// What every handler shares.
pub(crate) struct App {
    pub snapshot: RwLock<Arc<Snapshot>>,
    pub events: broadcast::Sender<String>,
    pub renders: worker::Queue,
    pub cache: Mutex<cache::Cache>,
    pub derived: Mutex<api::Derived>,
    pub token: Option<String>,
    pub max_size: [u32; 2],
    pub max_query: usize,
    pub request_timeout: Duration,
    pub backend: String,
}

impl App {
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.snapshot
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }
}

fn check_options(o: &ServeOptions) -> Result<(), ServeError> {
    if !o.bind.is_loopback() && o.token.as_deref().is_none_or(str::is_empty) {
        return Err(ServeError::Usage(format!(
            "binding to {} makes the store readable from other machines: give --token T \
             (or bind to 127.0.0.1)",
            o.bind
        )));
    }
    if let Some(t) = &o.token
        && (t.len() < 8
            || !t
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b)))
    {
        return Err(ServeError::Usage(
            "--token must be at least 8 characters of A-Z, a-z, 0-9, '-', '_' or '.'".into(),
        ));
    }
    let [w, h] = o.max_size;
    if !(16..=8192).contains(&w) || !(16..=8192).contains(&h) {
        return Err(ServeError::Usage(format!(
            "--max-size {w}x{h} must be 16-8192 a side"
        )));
    }
    Ok(())
}

/// Opens the store and the backend, binds, calls `ready` with the address and the backend's
/// description, then serves until the process ends.
pub fn serve(o: ServeOptions, ready: impl FnOnce(SocketAddr, &str)) -> Result<(), ServeError> {
    check_options(&o)?;
    let store = Store::open(&o.store)?;
    let marcher = Marcher::open(o.backend)?;
    let backend = marcher.describe();
    let renders = worker::start(marcher, o.queue);
    let (events, _) = broadcast::channel(64);
    let app = Arc::new(App {
        snapshot: RwLock::new(Arc::new(Snapshot {
            store,
            generation: 0,
        })),
        events,
        renders,
        cache: Mutex::new(cache::Cache::new(o.cache_bytes)),
        derived: Mutex::new(api::Derived::default()),
        token: o.token.clone(),
        max_size: o.max_size,
        max_query: o.max_query,
        request_timeout: o.request_timeout,
        backend: backend.clone(),
    });
    follow::start(app.clone(), o.store.clone(), o.poll);
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .map_err(|source| ServeError::Io {
            what: "cannot start the server runtime".into(),
            source,
        })?;
    runtime.block_on(async move {
        let addr = SocketAddr::new(o.bind, o.port);
        let listener = tokio::net::TcpListener::bind(addr)
            .await
            .map_err(|source| ServeError::Io {
                what: format!("cannot listen on {addr}"),
                source,
            })?;
        let local = listener.local_addr().map_err(|source| ServeError::Io {
            what: "cannot read the bound address".into(),
            source,
        })?;
        ready(local, &backend);
        accept_loop(listener, api::router(app), &o).await;
        Ok(())
    })
}

async fn accept_loop(listener: tokio::net::TcpListener, router: axum::Router, o: &ServeOptions) {
    let slots = Arc::new(tokio::sync::Semaphore::new(o.max_connections));
    loop {
        let Ok((stream, _)) = listener.accept().await else {
            // Out of descriptors and the like: wait a moment instead of spinning.
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            drop(stream);
            continue;
        };
        let service = TowerToHyperService::new(router.clone());
        let header_timeout = o.header_timeout;
        tokio::spawn(async move {
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .serve_connection(TokioIo::new(stream), service);
            // A client that goes away mid-request is its own business.
            let _ = conn.await;
            drop(slot);
        });
    }
}
