//! The frame budget: where the time of a render goes, stage by stage, for the first frame
//! of a process (store read, GPU start-up, upload and pipeline included) and for a further
//! frame of the same volume (a turntable's next frame).

use std::path::Path;
use std::time::Instant;

use stereoct_ingest::store::Store;

use crate::figures::png;
use crate::render::gpu::{GpuContext, GpuStages, ms_since};
use crate::render::pages::TileCache;
use crate::render::{
    Backend, Frame, Prepared, RenderError, RenderSpec, annotate_frame, camera_of, cpu, frame_info,
    pack, read_volume, reading_for, scene_for, to_rgba8,
};

/// The stages, in the order a frame goes through them.
pub const STAGES: [&str; 11] = [
    "load",
    "quantise",
    "scene",
    "gpu start",
    "upload",
    "pipeline",
    "march",
    "read-back",
    "annotate",
    "encode",
    "write",
];

/// Milliseconds per stage (indexed as [`STAGES`]) of one first frame and one further frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Budget {
    pub first: [f64; STAGES.len()],
    pub next: [f64; STAGES.len()],
}

/// Stage indices.
const LOAD: usize = 0;
const QUANTISE: usize = 1;
const SCENE: usize = 2;
const GPU_START: usize = 3;
const UPLOAD: usize = 4;
const MARCH: usize = 6;
const READBACK: usize = 7;
const ANNOTATE: usize = 8;
const ENCODE: usize = 9;
const WRITE: usize = 10;

/// Runs `spec` from a cold start as `render` does, stage by stage and one after another
/// (no overlap, so each stage's cost shows on its own): a first frame, then a further
/// frame turned by 36 degrees (a 10-frame turntable's step). `Backend::Auto` counts as the
/// GPU. Frames are written to `out_dir` and left there.
pub fn measure(
    store: &Store,
    spec: &RenderSpec,
    backend: Backend,
    out_dir: &Path,
) -> Result<Budget, RenderError> {
    let mut b = Budget::default();
    let t = Instant::now();
    let reading = reading_for(store, spec)?;
    let tiles = TileCache::new(TileCache::DEFAULT_BUDGET);
    let loaded = read_volume(store, spec, &reading, None, &tiles)?;
    b.first[LOAD] = ms_since(t);
    let t = Instant::now();
    let (packed, extent) = pack(&loaded, spec);
    let quant = packed.quant;
    drop(loaded);
    b.first[QUANTISE] = ms_since(t);
    let t = Instant::now();
    let mut camera = camera_of(spec)?;
    let scene = scene_for(&extent, &packed, quant, spec, camera);
    let mut prepared = Prepared {
        scene,
        packed,
        quant,
        extent,
    };
    b.first[SCENE] = ms_since(t);
    let t = Instant::now();
    let gpu = match backend {
        Backend::Cpu => None,
        Backend::Gpu | Backend::Auto => Some(GpuContext::new()?),
    };
    b.first[GPU_START] = ms_since(t);
    let info = frame_info(
        store,
        prepared.extent.first_layer + prepared.extent.dims[2] as u32 - 1,
    );
    let mut frame_spec = spec.clone();
    for (k, row) in [&mut b.first, &mut b.next].into_iter().enumerate() {
        if k == 1 {
            camera.azimuth_deg += 36.0;
            prepared.scene.set_camera(&camera);
            frame_spec.view = None;
            frame_spec.camera = camera;
        }
        let (scene, packed) = (&prepared.scene, &prepared.packed);
        // The march ends with RGBA8 pixels, as a frame's does (a GPU converts as it writes).
        let rgba = match &gpu {
            Some(g) => {
                let mut s = GpuStages::default();
                let rgba = g.render_rgba8(scene, packed, &mut s)?;
                row[UPLOAD..=READBACK].copy_from_slice(&[
                    s.upload_ms,
                    s.pipeline_ms,
                    s.march_ms,
                    s.readback_ms,
                ]);
                rgba
            }
            None => {
                let t = Instant::now();
                let rgba = to_rgba8(&cpu::render(scene, packed));
                row[MARCH] = ms_since(t);
                rgba
            }
        };
        let t = Instant::now();
        let mut frame = Frame {
            width: spec.size[0],
            height: spec.size[1],
            rgba,
            backend: String::new(),
        };
        annotate_frame(&mut frame, &frame_spec, &prepared, &info);
        row[ANNOTATE] = ms_since(t);
        let t = Instant::now();
        let bytes = png::encode_rgba(frame.width, frame.height, &frame.rgba)
            .map_err(|m| out_err(out_dir, m))?;
        row[ENCODE] = ms_since(t);
        let t = Instant::now();
        let path = out_dir.join(format!("budget-{k}.png"));
        png::write_atomic(&path, &bytes).map_err(|m| out_err(&path, m))?;
        row[WRITE] = ms_since(t);
    }
    Ok(b)
}

fn out_err(path: &Path, msg: String) -> RenderError {
    RenderError::Output {
        path: path.display().to_string(),
        msg,
    }
}
