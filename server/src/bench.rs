//! The load benchmark behind `stereoct bench --serve`: real HTTP clients against a running
//! server, one client dragging alone, then many at once, in interleaved rounds.

use std::net::SocketAddr;
use std::time::Instant;

use http_body_util::{BodyExt, Empty};
use hyper::body::Bytes;
use hyper_util::rt::TokioIo;

/// What the benchmark asks of the server.
#[derive(Debug, Clone)]
pub struct LoadParams {
    /// Frame size (a drag frame of the page is half its view).
    pub size: [u32; 2],
    /// Frames the lone client asks for each round, one after the other.
    pub single: usize,
    /// Clients at once in the concurrent part of a round.
    pub clients: usize,
    /// Frames each concurrent client asks for, one after the other.
    pub per_client: usize,
    pub rounds: usize,
}

/// End-to-end times (ms): request sent to the last byte of the PNG.
#[derive(Debug, Default)]
pub struct LoadTimes {
    pub single_ms: Vec<f64>,
    pub many_ms: Vec<f64>,
}

/// One client: a kept-alive connection asking for frames at `azimuths`, in turn.
async fn client(
    addr: SocketAddr,
    id: String,
    size: [u32; 2],
    azimuths: Vec<f64>,
) -> Result<Vec<f64>, String> {
    let stream = tokio::net::TcpStream::connect(addr)
        .await
        .map_err(|e| format!("cannot connect to {addr}: {e}"))?;
    let (mut sender, conn) = hyper::client::conn::http1::handshake(TokioIo::new(stream))
        .await
        .map_err(|e| format!("HTTP handshake with {addr}: {e}"))?;
    tokio::spawn(conn);
    let mut times = Vec::with_capacity(azimuths.len());
    for az in azimuths {
        let uri = format!(
            "/api/render.png?size={}x{}&azimuth={az:.2}",
            size[0], size[1]
        );
        let req = hyper::Request::get(&uri)
            .header(hyper::header::HOST, addr.to_string())
            .header("x-stereoct-client", &id)
            .body(Empty::<Bytes>::new())
            .map_err(|e| e.to_string())?;
        let t0 = Instant::now();
        let res = sender
            .send_request(req)
            .await
            .map_err(|e| format!("GET {uri}: {e}"))?;
        let status = res.status();
        let body = res
            .into_body()
            .collect()
            .await
            .map_err(|e| format!("GET {uri}: {e}"))?
            .to_bytes();
        times.push(t0.elapsed().as_secs_f64() * 1000.0);
        if status != hyper::StatusCode::OK || !body.starts_with(b"\x89PNG") {
            return Err(format!(
                "GET {uri}: {status}: {}",
                String::from_utf8_lossy(&body[..body.len().min(300)])
            ));
        }
    }
    Ok(times)
}

/// Runs the rounds against the server at `addr`. Every frame asks for a new azimuth, so
/// none is served from the server's cache, and the azimuths differ from run to run.
pub fn run(addr: SocketAddr, p: &LoadParams) -> Result<LoadTimes, String> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .enable_time()
        .build()
        .map_err(|e| format!("cannot start the client runtime: {e}"))?;
    rt.block_on(async {
        let mut out = LoadTimes::default();
        // A fresh fraction of a degree each run: a cache keyed by view anywhere below
        // (Mesa keeps compiled shader variants on disk) must not make a rerun look fast.
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let mut az = 0.05 + 0.9 * f64::from(nanos) / 1e9;
        let mut next = |n: usize| -> Vec<f64> {
            (0..n)
                .map(|_| {
                    az += 1.0;
                    az
                })
                .collect()
        };
        // Warm-up: the server reads and uploads the volume once.
        client(addr, "warm-up".into(), p.size, next(1)).await?;
        for round in 0..p.rounds {
            let lone = client(addr, format!("lone-{round}"), p.size, next(p.single));
            out.single_ms.extend(lone.await?);
            let tasks: Vec<_> = (0..p.clients)
                .map(|c| {
                    let frames = next(p.per_client);
                    tokio::spawn(client(addr, format!("c{round}-{c}"), p.size, frames))
                })
                .collect();
            for t in tasks {
                out.many_ms.extend(t.await.map_err(|e| e.to_string())??);
            }
        }
        Ok(out)
    })
}

/// `min / p50 / p95 / max` of `ms`.
pub fn spread(ms: &[f64]) -> [f64; 4] {
    let mut v = ms.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return [f64::NAN; 4];
    }
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    [q(0.0), q(0.5), q(0.95), q(1.0)]
}

#[cfg(test)]
mod tests {
    use super::spread;

    #[test]
    fn spread_takes_the_nearest_rank() {
        let ms: Vec<f64> = (1..=21).rev().map(f64::from).collect();
        assert_eq!(spread(&ms), [1.0, 11.0, 20.0, 21.0]);
        assert_eq!(spread(&[4.0]), [4.0; 4]);
        assert!(spread(&[]).iter().all(|v| v.is_nan()));
    }
}
