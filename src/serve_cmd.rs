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
