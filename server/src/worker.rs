//! The render thread: owns the backend (a GPU context is opened once) and keeps the last
//! volume resident, so a request that changes only the camera or the transfer function
//! rebuilds the scene and marches, without reading or uploading the volume again.

use std::collections::HashMap;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use stereoct_engine::figures::png;
use stereoct_engine::render::lod::Reading;
use stereoct_engine::render::pages::TileCache;
use stereoct_engine::render::{self, Marched, Marcher, Prepared, RenderError, RenderSpec};
use tokio::sync::oneshot;

use crate::Snapshot;

/// Why a render did not give an image.
#[derive(Debug)]
pub enum Refusal {
    /// The queue is full: try again later (503).
    Busy,
    /// A newer request of the same client came before this one started (204, no image).
    Superseded,
    /// The spec cannot be rendered from this store (400).
    Spec(String),
    /// The backend failed (500).
    Failed(String),
}

pub struct Rendered {
    pub png: Vec<u8>,
    pub render_ms: f64,
}

struct Job {
    snapshot: Arc<Snapshot>,
    spec: RenderSpec,
    /// The client and the number of this request among its requests.
    client: Option<(String, u64)>,
    reply: oneshot::Sender<Result<Rendered, Refusal>>,
}

/// Clients remembered for superseding at most; beyond, the oldest are forgotten.
const MAX_CLIENTS: usize = 4096;

/// The sending side: handlers put jobs in, the render thread takes them out.
pub struct Queue {
    jobs: SyncSender<Job>,
    /// Each client's newest request number.
    latest: Arc<Mutex<HashMap<String, u64>>>,
}

impl Queue {
    /// Queues a render; the answer comes on the returned receiver.
    pub fn submit(
        &self,
        snapshot: Arc<Snapshot>,
        spec: RenderSpec,
        client: Option<String>,
    ) -> Result<oneshot::Receiver<Result<Rendered, Refusal>>, Refusal> {
        let client = client.map(|id| {
            let mut latest = self.latest.lock().unwrap_or_else(|e| e.into_inner());
            if latest.len() >= MAX_CLIENTS && !latest.contains_key(&id) {
                latest.clear();
            }
            let n = latest.entry(id.clone()).or_insert(0);
            *n += 1;
            (id, *n)
        });
        let (reply, rx) = oneshot::channel();
        let job = Job {
            snapshot,
            spec,
            client,
            reply,
        };
        match self.jobs.try_send(job) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(Refusal::Busy),
            Err(TrySendError::Disconnected(_)) => {
                Err(Refusal::Failed("the render thread has stopped".into()))
            }
        }
    }
}

/// Starts the render thread with room for `queue` waiting jobs.
pub fn start(marcher: Marcher, queue: usize) -> Queue {
    let (jobs, rx) = sync_channel(queue.max(1));
    let latest = Arc::new(Mutex::new(HashMap::new()));
    let l2 = latest.clone();
    std::thread::Builder::new()
        .name("render".into())
        .spawn(move || run(&marcher, &rx, &l2))
        .map_or_else(
            |e| eprintln!("error: cannot start the render thread: {e}"),
            drop,
        );
    Queue { jobs, latest }
}

/// What decides whether a resident volume serves a spec: everything [`render::load`] and
/// the quantiser read, and the levels it reads (a paged volume's follow the view's
/// footprint).
#[derive(Debug, Clone)]
struct VolumeKey {
    generation: u64,
    reading: Reading,
    channel: String,
    layers: Option<[u32; 2]>,
    crop_mm: Option<[f64; 4]>,
    geometry: bool,
    quant_range_um: Option<[f64; 2]>,
}

impl VolumeKey {
    fn serves(&self, other: &VolumeKey) -> bool {
        let rest = |k: &VolumeKey| {
            (
                k.generation,
                k.channel.clone(),
                k.layers,
                k.crop_mm,
                k.geometry,
                k.quant_range_um,
            )
        };
        rest(self) == rest(other) && self.reading.serves(&other.reading)
    }

    fn of(generation: u64, reading: Reading, spec: &RenderSpec) -> VolumeKey {
        VolumeKey {
            generation,
            reading,
            channel: spec.channel.clone(),
            layers: spec.layers,
            crop_mm: spec.crop_mm,
            geometry: spec.geometry.overlay,
            quant_range_um: spec.quant_range_um,
        }
    }
}

struct Resident {
    key: VolumeKey,
    prepared: Prepared,
    /// What the scene was built from, less the camera and the image size.
    scene_of: RenderSpec,
}

/// The parts of a spec a scene's transfer function and skipping structure depend on: all
/// but the camera and the image size, which [`Scene::set_view`] changes in place.
///
/// [`Scene::set_view`]: stereoct_engine::render::scene::Scene::set_view
fn scene_part(spec: &RenderSpec) -> RenderSpec {
    RenderSpec {
        camera: Default::default(),
        view: None,
        size: [0, 0],
        ..spec.clone()
    }
}

/// A marched frame on its way to the finishing thread, with whom to answer and when the
/// render began.
type Finishing = (Marched, oneshot::Sender<Result<Rendered, Refusal>>, Instant);

fn run(marcher: &Marcher, rx: &Receiver<Job>, latest: &Mutex<HashMap<String, u64>>) {
    let mut resident: Option<Resident> = None;
    // Pages of a new view are cut from the tiles the last views read.
    let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
    // Frames are converted, annotated and encoded on a second thread while the next
    // marches; one waits for it at most, so memory stays at a few frames.
    let (finish, finishing) = sync_channel::<Finishing>(1);
    std::thread::scope(|scope| {
        let finisher = std::thread::Builder::new().name("finish".into());
        let started = finisher.spawn_scoped(scope, move || {
            for (marched, reply, t0) in finishing {
                let frame = marched.into_frame();
                let out = png::encode_rgba(frame.width, frame.height, &frame.rgba)
                    .map_err(Refusal::Failed)
                    .map(|png| Rendered {
                        png,
                        render_ms: t0.elapsed().as_secs_f64() * 1000.0,
                    });
                // The client may have gone; its image is then simply dropped.
                let _ = reply.send(out);
            }
        });
        if let Err(e) = started {
            // Without it no frame is answered: stop, so requests get "stopped" (500).
            eprintln!("error: cannot start the frame-finishing thread: {e}");
            return;
        }
        while let Ok(job) = rx.recv() {
            if let Some((id, n)) = &job.client {
                let newest = latest
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .get(id)
                    .copied();
                if newest.is_some_and(|m| m > *n) {
                    let _ = job.reply.send(Err(Refusal::Superseded));
                    continue;
                }
            }
            let t0 = Instant::now();
            match render_one(marcher, &mut resident, &tiles, &job) {
                Ok(marched) => {
                    if finish.send((marched, job.reply, t0)).is_err() {
                        break;
                    }
                }
                Err(refusal) => {
                    let _ = job.reply.send(Err(refusal));
                }
            }
        }
        drop(finish);
    });
}

fn render_one(
    marcher: &Marcher,
    resident: &mut Option<Resident>,
    tiles: &TileCache,
    job: &Job,
) -> Result<Marched, Refusal> {
    let store = &job.snapshot.store;
    let spec = &job.spec;
    let refusal = |e: RenderError| match e {
        RenderError::Usage(m) => Refusal::Spec(m),
        other => Refusal::Failed(other.to_string()),
    };
    let limited = marcher.within_limits(spec);
    let reading = render::reading_for(store, &limited).map_err(refusal)?;
    let key = VolumeKey::of(job.snapshot.generation, reading, spec);
    let r = match resident.take() {
        Some(mut r) if r.key.serves(&key) => {
            let camera = render::camera_of(spec).map_err(refusal)?;
            let scene_of = scene_part(spec);
            if scene_of == r.scene_of {
                // A drag: only the camera moved (and the size, between drag and full frames).
                r.prepared
                    .scene
                    .set_view(&camera, spec.size[0], spec.size[1]);
            } else {
                r.prepared.scene = render::scene_for(
                    &r.prepared.extent,
                    &r.prepared.packed,
                    r.prepared.quant,
                    spec,
                    camera,
                );
                r.scene_of = scene_of;
            }
            r
        }
        _ => {
            // The old volume goes before the new one is read: two need not fit at once.
            let prepared = render::load_cached(store, &limited, None, tiles).map_err(refusal)?;
            Resident {
                key,
                prepared,
                scene_of: scene_part(spec),
            }
        }
    };
    let last = spec
        .layers
        .map_or_else(|| store.layers().last().copied().unwrap_or(1), |l| l[1]);
    let info = render::frame_info(store, last);
    let marched = render::march_frame(marcher, spec, &r.prepared, &info);
    *resident = Some(r);
    marched.map_err(refusal)
}
