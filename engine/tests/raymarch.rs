//! Analytic properties of the ray march, on the CPU reference and the GPU, and GPU-vs-CPU
//! agreement. Each property is two tests, `NAME::cpu` and `NAME::gpu`; the GPU ones are
//! ignored (and listed as such) unless asked for, as `STEREOCT_REQUIRE_GPU=1 bash
//! tests/run.sh` does (`cargo test -- --ignored gpu`); then a missing adapter fails them.

#![allow(clippy::unwrap_used)]

use stereoct_engine::render::cpu;
use stereoct_engine::render::gpu::GpuContext;
use stereoct_engine::render::scene::{
    CameraSpec, FLAG_GRID, Projection, Scene, SceneSpec, Skipping,
};
use stereoct_engine::render::tf::{Mode, TfPoint, TransferSpec, sigma_from_opacity};
use stereoct_engine::render::volume::{NO_PAGE, Packed, PageTable, Quantizer, Volume};

fn volume(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> f32) -> Volume {
    let mut values = Vec::with_capacity(dims[0] * dims[1] * dims[2]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                values.push(f(i, j, k));
            }
        }
    }
    Volume {
        dims,
        voxel_mm: [0.24, 0.24, 0.06],
        box_min_mm: [0.0, 0.0, 0.0],
        values,
        geometry: Vec::new(),
        first_layer: 1,
        channel: "unfused".into(),
        level: 0,
    }
}

/// White everywhere with one opacity (per 0.24 mm).
fn white(opacity: f64) -> TransferSpec {
    TransferSpec {
        points: Some(vec![
            TfPoint {
                value_um: -200.0,
                color: [1.0; 3],
                opacity,
            },
            TfPoint {
                value_um: 200.0,
                color: [1.0; 3],
                opacity,
            },
        ]),
        ..TransferSpec::default()
    }
}

fn spec(w: u32, h: u32, camera: CameraSpec) -> SceneSpec {
    SceneSpec {
        width: w,
        height: h,
        camera,
        z_exaggeration: 1.0,
        mode: Mode::Composite,
        step_fraction: 0.5,
        skipping: Skipping::Grid,
        jitter: true,
        geometry: None,
        background: [0.0; 3],
        clip_plane: None,
    }
}

fn scene(v: &Volume, tf: &TransferSpec, s: &SceneSpec) -> (Scene, Packed) {
    let packed = Packed::new(v, Quantizer::HEIGHTS);
    let lut = tf.lut(&Quantizer::HEIGHTS);
    (
        Scene::build(&packed, v.box_min_mm, v.voxel_mm, lut, s),
        packed,
    )
}

/// The marcher a test runs on.
enum Marcher {
    Cpu,
    Gpu(Box<GpuContext>),
}

impl Marcher {
    /// The GPU; a test that asked for it fails without an adapter.
    fn gpu() -> Marcher {
        Marcher::Gpu(Box::new(
            GpuContext::new().unwrap_or_else(|e| panic!("a GPU test needs an adapter: {e}")),
        ))
    }

    fn name(&self) -> &'static str {
        match self {
            Marcher::Cpu => "cpu",
            Marcher::Gpu(_) => "gpu",
        }
    }

    fn render(&self, scene: &Scene, packed: &Packed) -> Vec<[f32; 3]> {
        match self {
            Marcher::Cpu => cpu::render(scene, packed),
            Marcher::Gpu(g) => g.render(scene, packed).unwrap(),
        }
    }
}

/// `NAME::cpu` and `NAME::gpu` running `check` on each marcher; the GPU one only on request.
macro_rules! on_both_marchers {
    ($($name:ident),* $(,)?) => {$(
        mod $name {
            #[test]
            fn cpu() {
                super::$name(&super::Marcher::Cpu);
            }

            #[test]
            #[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
            fn gpu() {
                super::$name(&super::Marcher::gpu());
            }
        }
    )*};
}

on_both_marchers!(
    uniform_slab_transmits_exp_minus_sigma_l,
    one_bright_voxel_lands_on_the_predicted_pixel,
    block_of_10_by_10_by_40_voxels_is_square_from_the_front,
    nan_voxels_and_the_hidden_band_are_invisible,
    skipping_matches_brute_force,
    mip_and_minip_pick_the_extremes,
    clip_plane_cuts_away_its_side,
    slab_transmission_does_not_depend_on_the_step,
    a_paged_slab_transmits_exp_minus_sigma_l_through_every_page,
);

fn top() -> CameraSpec {
    CameraSpec::view("top").unwrap()
}

fn uniform_slab_transmits_exp_minus_sigma_l(m: &Marcher) {
    let opacity = 0.3;
    let v = volume([20, 20, 10], |_, _, _| 0.05);
    let tf = white(opacity);
    let (scene, packed) = scene(&v, &tf, &spec(64, 48, top()));
    let sigma = sigma_from_opacity(opacity, 0.24);
    let l = 10.0 * 0.06;
    let want = 1.0 - (-sigma * l).exp();
    let (name, img) = (m.name(), m.render(&scene, &packed));
    let c = img[24 * 64 + 28][0] as f64;
    assert!(
        (c - want).abs() < 2e-4,
        "{name}: {c} vs 1 - exp(-sigma L) = {want}"
    );
    // A slab twice as thick transmits the square.
    let v2 = volume([20, 20, 20], |_, _, _| 0.05);
    let (scene2, packed2) = self::scene(&v2, &tf, &spec(64, 48, top()));
    let c2 = cpu::render(&scene2, &packed2)[24 * 64 + 28][0] as f64;
    assert!((c2 - (1.0 - (-sigma * 2.0 * l).exp())).abs() < 2e-4, "{c2}");
}

fn one_bright_voxel_lands_on_the_predicted_pixel(m: &Marcher) {
    let (ti, tj, tk) = (30usize, 10usize, 2usize);
    let v = volume([50, 40, 5], |i, j, k| {
        if (i, j, k) == (ti, tj, tk) {
            0.1
        } else {
            f32::NAN
        }
    });
    let (w, h) = (500u32, 400u32);
    let tf = TransferSpec {
        opacity_ref_mm: 0.06,
        ..white(0.99)
    };
    let (scene, packed) = scene(&v, &tf, &spec(w, h, top()));
    // Project the voxel centre with the camera the scene built.
    let p = scene.params;
    let c = [
        (ti as f32 + 0.5) * 0.24,
        (tj as f32 + 0.5) * 0.24,
        (tk as f32 + 0.5) * 0.06,
    ];
    let rel = [
        c[0] - p.cam_origin[0],
        c[1] - p.cam_origin[1],
        c[2] - p.cam_origin[2],
    ];
    let u = (rel[0] * p.cam_right[0] + rel[1] * p.cam_right[1] + rel[2] * p.cam_right[2])
        / p.cam_right[3];
    let vv = (rel[0] * p.cam_up[0] + rel[1] * p.cam_up[1] + rel[2] * p.cam_up[2]) / p.cam_up[3];
    let px = (u + 1.0) / 2.0 * w as f32;
    let py = (1.0 - vv) / 2.0 * h as f32;
    let (name, img) = (m.name(), m.render(&scene, &packed));
    let lit: Vec<(f32, f32)> = (0..img.len())
        .filter(|&k| img[k][0] > 0.5)
        .map(|k| ((k % w as usize) as f32 + 0.5, (k / w as usize) as f32 + 0.5))
        .collect();
    // 0.24 mm at this framing is a few pixels across: a small square, nothing else.
    assert!(
        (4..400).contains(&lit.len()),
        "{name}: {} lit pixels",
        lit.len()
    );
    let n = lit.len() as f32;
    let cx = lit.iter().map(|p| p.0).sum::<f32>() / n;
    let cy = lit.iter().map(|p| p.1).sum::<f32>() / n;
    assert!(
        (cx - px).abs() <= 1.0 && (cy - py).abs() <= 1.0,
        "{name}: drawn at ({cx}, {cy}), predicted ({px}, {py})"
    );
    assert!(
        img.iter().map(|c| c[0]).fold(0.0, f32::max) > 0.9,
        "{name}: the voxel is too faint"
    );
}

fn block_of_10_by_10_by_40_voxels_is_square_from_the_front(m: &Marcher) {
    let v = volume([30, 30, 60], |i, j, k| {
        if (10..20).contains(&i) && (10..20).contains(&j) && (10..50).contains(&k) {
            0.05
        } else {
            f32::NAN
        }
    });
    let front = CameraSpec {
        projection: Projection::Orthographic,
        ..CameraSpec::view("front").unwrap()
    };
    let (scene, packed) = scene(&v, &white(0.99), &spec(400, 400, front));
    let (name, img) = (m.name(), m.render(&scene, &packed));
    let lit: Vec<(usize, usize)> = (0..400 * 400)
        .filter(|&k| img[k][0] > 0.5)
        .map(|k| (k % 400, k / 400))
        .collect();
    let (x0, x1) = (
        lit.iter().map(|p| p.0).min().unwrap(),
        lit.iter().map(|p| p.0).max().unwrap(),
    );
    let (y0, y1) = (
        lit.iter().map(|p| p.1).min().unwrap(),
        lit.iter().map(|p| p.1).max().unwrap(),
    );
    let (bw, bh) = ((x1 - x0 + 1) as i64, (y1 - y0 + 1) as i64);
    assert!(bw > 40, "{name}: block only {bw} px wide");
    assert!((bw - bh).abs() <= 2, "{name}: {bw} x {bh} px, not square");
}

fn nan_voxels_and_the_hidden_band_are_invisible(m: &Marcher) {
    let v = volume([20, 20, 6], |_, _, _| f32::NAN);
    let (scene, packed) = scene(&v, &white(0.9), &spec(64, 48, CameraSpec::default()));
    assert!(
        scene.nodes.is_empty(),
        "an all-NaN volume has no occupied bricks"
    );
    let (name, img) = (m.name(), m.render(&scene, &packed));
    assert!(
        img.iter().all(|c| *c == [0.0; 3]),
        "{name}: NaN drew something"
    );
    // Left half 29 um (inside +-30 um), right half 31 um: only the right half shows.
    let v = volume([40, 20, 6], |i, _, _| if i < 20 { 0.029 } else { 0.031 });
    let tf = TransferSpec {
        hidden_band_um: Some([0.0, 30.0]),
        ..white(0.9)
    };
    let (scene, packed) = self::scene(&v, &tf, &spec(200, 100, top()));
    let (name, img) = (m.name(), m.render(&scene, &packed));
    let row = &img[50 * 200..51 * 200];
    let lit: Vec<usize> = (0..200).filter(|&x| row[x][0] > 0.5).collect();
    assert!(!lit.is_empty(), "{name}: the visible half is missing");
    let mid = lit[0];
    assert!(
        (90..=110).contains(&mid),
        "{name}: visible from x = {mid}, expected the middle"
    );
    assert!(
        (0..mid).all(|x| row[x][0] == 0.0),
        "{name}: the hidden half shows"
    );
}

fn skipping_matches_brute_force(m: &Marcher) {
    // Sparse blobs in a hidden background: what skipping is for.
    let v = volume([80, 60, 30], |i, j, k| {
        let blob = |ci: f32, cj: f32, ck: f32, r: f32| {
            let d = ((i as f32 - ci).powi(2)
                + (j as f32 - cj).powi(2)
                + ((k as f32 - ck) * 0.5).powi(2))
            .sqrt();
            d < r
        };
        if blob(20.0, 20.0, 10.0, 6.0) {
            0.12
        } else if blob(60.0, 40.0, 20.0, 8.0) {
            -0.1
        } else if (i + j + k) % 17 == 0 {
            f32::NAN
        } else {
            0.01
        }
    });
    let tf = TransferSpec {
        hidden_band_um: Some([0.0, 30.0]),
        opacity: 0.6,
        ..TransferSpec::default()
    };
    for camera in [
        CameraSpec::default(),
        top(),
        CameraSpec::view("front").unwrap(),
        CameraSpec {
            projection: Projection::Perspective,
            ..CameraSpec::default()
        },
    ] {
        let mut s = spec(160, 120, camera);
        s.skipping = Skipping::Off;
        let (without, packed) = scene(&v, &tf, &s);
        assert!(
            cpu::spans_scene(&without).is_none(),
            "spans of a brute-force scene"
        );
        let b = m.render(&without, &packed);
        // f32 on both; the GPU's fused multiply-adds move the last bits.
        let tolerance = if m.name() == "gpu" { 1e-4 } else { 1e-5 };
        for skipping in [Skipping::Bvh, Skipping::Grid] {
            s.skipping = skipping;
            let (with, _) = scene(&v, &tf, &s);
            match skipping {
                Skipping::Bvh => {
                    assert!(!with.nodes.is_empty() && with.boxes.len() < 80 * 60 * 30 / 512)
                }
                _ => {
                    // The two blobs and the bricks they touch, not the hidden background.
                    let on = with.occupied_bricks();
                    let total: u32 = with.params.grid[..3].iter().product();
                    assert!(with.params.dims[3] & FLAG_GRID != 0);
                    assert!(on > 20 && on * 10 < total, "{on} of {total} bricks");
                    // Clear bricks far from the blobs jump further than one brick.
                    let far = with.cells.iter().flat_map(|w| w.to_le_bytes()).max();
                    assert!(far > Some(2), "largest jump {far:?}");
                }
            }
            let a = m.render(&with, &packed);
            let worst = worst_difference(&a, &b);
            assert!(
                worst < tolerance,
                "{}: {camera:?}: {skipping:?} differs from brute force by {worst}",
                m.name()
            );
            assert!(a.iter().any(|c| c[0] > 0.3), "nothing drawn");
            if skipping == Skipping::Grid {
                // The benchmark's measured floor: the grid's samples, given as spans.
                let spans = cpu::spans_scene(&with).expect("a grid scene has spans");
                let worst = worst_difference(&m.render(&spans, &packed), &b);
                assert!(
                    worst < tolerance,
                    "{}: {camera:?}: the spans differ from brute force by {worst}",
                    m.name()
                );
                let (g, sp) = (cpu::count(&with, &packed), cpu::count(&spans, &packed));
                assert_eq!(
                    (sp.samples, sp.visible, sp.jumps),
                    (g.samples, g.visible, 0)
                );
            }
        }
    }
}

/// The largest difference of any channel of any pixel between two frames.
fn worst_difference(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| (0..3).map(move |c| (x[c] - y[c]).abs()))
        .fold(0.0f32, f32::max)
}

#[test]
fn dense_volumes_march_brute_force() {
    // Everything visible: the grid would check every sample for nothing.
    let v = volume([40, 30, 12], |i, _, _| 0.05 + i as f32 * 1e-3);
    let tf = TransferSpec {
        hidden_band_um: Some([0.0, 30.0]),
        ..TransferSpec::default()
    };
    let (dense, _) = scene(&v, &tf, &spec(64, 48, top()));
    assert_eq!(dense.params.dims[3] & FLAG_GRID, 0);
    assert!(dense.cells.is_empty());
    // Half hidden: the grid stays.
    let v = volume([40, 30, 12], |i, _, _| if i < 20 { 0.0 } else { 0.05 });
    let (sparse, _) = scene(&v, &tf, &spec(64, 48, top()));
    assert_ne!(sparse.params.dims[3] & FLAG_GRID, 0);
    let on = sparse.occupied_bricks();
    assert_eq!(
        on,
        10 * 15 * 3,
        "bricks of x >= 20 (2 x 2 x 4 bricks of a 40 x 30 x 12 grid)"
    );
}

fn mip_and_minip_pick_the_extremes(m: &Marcher) {
    let vals = [0.05f32, 0.15, 0.1, -0.12];
    let v = volume([10, 10, 4], |_, _, k| vals[k]);
    let tf = TransferSpec {
        colormap: stereoct_engine::figures::colormap::Colormap::Grayscale,
        ..TransferSpec::default()
    };
    let mut s = spec(40, 40, top());
    s.mode = Mode::Mip;
    let (scene, packed) = scene(&v, &tf, &s);
    let gray = |mm: f64| ((mm + 0.2) / 0.4) as f32;
    let (name, img) = (m.name(), m.render(&scene, &packed));
    assert!(
        (img[20 * 40 + 20][0] - gray(0.15)).abs() < 2e-3,
        "{name}: MIP {:?}",
        img[20 * 40 + 20]
    );
    s.mode = Mode::Minip;
    let (scene, packed) = self::scene(&v, &tf, &s);
    let (name, img) = (m.name(), m.render(&scene, &packed));
    assert!(
        (img[20 * 40 + 20][0] - gray(-0.12)).abs() < 2e-3,
        "{name}: MinIP {:?}",
        img[20 * 40 + 20]
    );
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_matches_the_cpu_reference() {
    let g = Marcher::gpu();
    let v = volume([120, 90, 40], |i, j, k| {
        let x = i as f32 * 0.24;
        let y = j as f32 * 0.24;
        let z = 0.08 * (x / 3.0).sin() * (y / 4.0).cos() + 0.002 * k as f32;
        if (i * 7 + j * 3 + k) % 29 == 0 {
            f32::NAN
        } else {
            z
        }
    });
    let tf = TransferSpec {
        hidden_band_um: Some([0.0, 30.0]),
        opacity: 0.5,
        ..TransferSpec::default()
    };
    let mut s = spec(256, 192, CameraSpec::default());
    s.background = [0.97, 0.97, 0.98];
    let (scene, packed) = scene(&v, &tf, &s);
    assert_gpu_matches_cpu(&g, &scene, &packed, "gpu_vs_cpu.png");
}

/// The GPU's frame of `scene` is the CPU reference's, as 8-bit pixels, to within the
/// tolerance of the golden images (a failure leaves a diff image named `failure`).
fn assert_gpu_matches_cpu(g: &Marcher, scene: &Scene, packed: &Packed, failure: &str) {
    let (c, gp) = (cpu::render(scene, packed), g.render(scene, packed));
    let [w, h, ..] = scene.params.image;
    let dir = std::env::temp_dir().join("stereoct-test-failures");
    let r = stereoct_engine::figures::compare::check(
        &stereoct_engine_rgba(&c),
        &stereoct_engine_rgba(&gp),
        w,
        h,
        3,
        0.002,
        &dir.join(failure),
    );
    assert!(r.is_ok(), "{}", r.unwrap_err());
}

/// A volume larger than one upload slab (4 MiB, see `UPLOAD_SLAB_BYTES` in gpu.rs) reaches
/// the GPU whole: 320 x 300 x 40 voxels are 7.7 MB of words, two slabs or more on any
/// adapter's row width, and the frame (looking down, where the top layers, last in the
/// words, lie in front) matches the CPU reference's.
#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_volumes_of_several_upload_slabs_match_the_cpu_reference() {
    let g = Marcher::gpu();
    let v = volume([320, 300, 40], |i, j, k| {
        let (x, y) = (i as f32 * 0.24, j as f32 * 0.24);
        0.06 * (x / 5.0).sin() * (y / 7.0).cos() + 0.004 * k as f32 - 0.08
    });
    let tf = TransferSpec {
        opacity: 0.3,
        ..TransferSpec::default()
    };
    let (scene, packed) = scene(&v, &tf, &spec(256, 192, top()));
    assert!(packed.words().0.len() * 4 > 4 << 20, "one slab holds it");
    assert_gpu_matches_cpu(&g, &scene, &packed, "gpu_vs_cpu_slabs.png");
}

/// Dealing workgroup rows out of order changes which thread marches a pixel, never its
/// value: in-order and dealt dispatches give the same bytes, also for an image whose
/// height is not a whole number of workgroups, and the CPU reference agrees.
#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_rows_dealt_or_in_order_give_the_same_image() {
    let Marcher::Gpu(mut g) = Marcher::gpu() else {
        unreachable!()
    };
    let v = volume([60, 50, 30], |i, j, k| {
        0.05 * ((i as f32 / 7.0).sin() + (j as f32 / 5.0).cos()) + 0.003 * k as f32
    });
    let tf = TransferSpec::default();
    let s = spec(203, 157, CameraSpec::default());
    let (scene, packed) = scene(&v, &tf, &s);
    g.set_deal_rows(true);
    let dealt = g.render(&scene, &packed).unwrap();
    g.set_deal_rows(false);
    let in_order = g.render(&scene, &packed).unwrap();
    let bits =
        |img: &[[f32; 3]]| -> Vec<u32> { img.iter().flat_map(|p| p.map(f32::to_bits)).collect() };
    assert_eq!(bits(&dealt), bits(&in_order));
    let c = cpu::render(&scene, &packed);
    let worst = worst_difference(&c, &dealt);
    assert!(worst < 2e-3, "gpu and cpu differ by {worst}");
    // Some pixels show the volume, or equal images would prove nothing.
    assert!(c.iter().filter(|p| p[0] > 0.05).count() > 1000);
}

/// The shader's RGBA8 output is the float output converted as the CPU converts it, byte
/// for byte: halves round away from zero (a background channel lands on one exactly, where
/// rounding halves to even gives one less), pixels outside the footprint are the
/// background, and a box out of view gives the background alone.
#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_rgba8_frames_are_its_float_frames_converted() {
    let Marcher::Gpu(g) = Marcher::gpu() else {
        unreachable!()
    };
    // A channel whose value times 255 is an even number and a half, exactly in f32.
    let k = (0..255u8)
        .step_by(2)
        .find(|&k| ((f32::from(k) + 0.5) / 255.0) * 255.0 == f32::from(k) + 0.5)
        .unwrap();
    let half = (f32::from(k) + 0.5) / 255.0;
    let v = volume([60, 50, 30], |i, j, k| {
        0.05 * ((i as f32 / 7.0).sin() + (j as f32 / 5.0).cos()) + 0.003 * k as f32
    });
    let tf = TransferSpec::default();
    let far = CameraSpec {
        target_mm: Some([1000.0, 1000.0, 0.0]),
        ..CameraSpec::default()
    };
    for (camera, w, h) in [(CameraSpec::default(), 203, 157), (far, 64, 48)] {
        let mut s = spec(w, h, camera);
        s.background = [half, 0.5, 0.9];
        let (scene, packed) = scene(&v, &tf, &s);
        let bytes = g
            .render_rgba8(&scene, &packed, &mut Default::default())
            .unwrap();
        let floats = g.render(&scene, &packed).unwrap();
        let want = stereoct_engine::render::to_rgba8(&floats);
        assert_eq!(bytes.len(), want.len());
        let differ = bytes.iter().zip(&want).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "{w} x {h}: {differ} bytes differ");
        let bg = [k + 1, 128, 230, 255];
        let at_bg = bytes.chunks_exact(4).filter(|p| *p == bg).count();
        let [x0, y0, x1, y1] = scene.footprint();
        if w == 64 {
            assert!(x1 == x0 || y1 == y0, "out of view: empty footprint");
            assert_eq!(at_bg, (w * h) as usize);
        } else {
            // Rays inside the footprint that miss the box, converted by the shader.
            let inside = (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| {
                    let i = ((y * w + x) * 4) as usize;
                    bytes[i..i + 4] == bg
                })
                .count();
            assert!(
                inside > 100,
                "{inside} background pixels inside the footprint"
            );
            let shown = (w * h) as usize - at_bg;
            assert!(shown > 3000, "the volume shows in {shown} pixels");
        }
    }
}

fn stereoct_engine_rgba(img: &[[f32; 3]]) -> Vec<u8> {
    img.iter()
        .flat_map(|p| [p[0], p[1], p[2], 1.0].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
        .collect()
}

#[test]
fn shaders_validate_with_naga() {
    let mut checked = 0;
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../shaders")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            let src = std::fs::read_to_string(&path).unwrap();
            let module = naga::front::wgsl::parse_str(&src)
                .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&src)));
            naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::all(),
            )
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&src)));
            checked += 1;
        }
    }
    assert!(checked >= 1, "no shaders found");
    assert_eq!(
        stereoct_engine::render::gpu::RAYMARCH_WGSL,
        include_str!("../../shaders/raymarch.wgsl")
    );
}

/// The shader's brick size is the one the scene builds its distances for.
#[test]
fn shader_brick_matches_rust() {
    let src = stereoct_engine::render::gpu::RAYMARCH_WGSL;
    let [x, y, z] = stereoct_engine::render::scene::BRICK;
    let want = format!("const BRICK: vec3<u32> = vec3<u32>({x}u, {y}u, {z}u);");
    assert!(src.contains(&want), "the shader lacks {want}");
}

#[test]
fn shader_struct_offsets_match_rust() {
    let src = stereoct_engine::render::gpu::RAYMARCH_WGSL;
    let module = naga::front::wgsl::parse_str(src).unwrap();
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    let find = |name: &str| {
        module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(name))
            .map(|(h, t)| (h, t.inner.clone()))
            .unwrap()
    };
    let check = |name: &str, size: usize, offsets: &[(&str, usize)]| {
        let (h, inner) = find(name);
        assert_eq!(layouter[h].size as usize, size, "{name} size");
        if let naga::TypeInner::Struct { members, .. } = inner {
            for (field, off) in offsets {
                let m = members
                    .iter()
                    .find(|m| m.name.as_deref() == Some(*field))
                    .unwrap();
                assert_eq!(m.offset as usize, *off, "{name}.{field}");
            }
        } else {
            panic!("{name} is not a struct");
        }
    };
    use std::mem::{offset_of, size_of};
    use stereoct_engine::render::scene::{GpuBox, GpuNode, RayParams};
    check(
        "Params",
        size_of::<RayParams>(),
        &[
            ("cam_origin", offset_of!(RayParams, cam_origin)),
            ("voxel", offset_of!(RayParams, voxel)),
            ("dims", offset_of!(RayParams, dims)),
            ("image", offset_of!(RayParams, image)),
            ("geometry", offset_of!(RayParams, geometry)),
            ("misc", offset_of!(RayParams, misc)),
        ],
    );
    check(
        "Node",
        size_of::<GpuNode>(),
        &[
            ("count", offset_of!(GpuNode, count)),
            ("max", offset_of!(GpuNode, max)),
            ("first", offset_of!(GpuNode, first)),
        ],
    );
    check(
        "Box3",
        size_of::<GpuBox>(),
        &[("max", offset_of!(GpuBox, max))],
    );
}

fn clip_plane_cuts_away_its_side(m: &Marcher) {
    // A slab 40 voxels wide, cut at x = 4.8 mm (half way): only x <= 4.8 mm remains.
    let v = volume([40, 20, 6], |_, _, _| 0.05);
    let mut s = spec(200, 100, top());
    s.clip_plane = Some(([1.0, 0.0, 0.0], 4.8));
    let (half, packed) = scene(&v, &white(0.9), &s);
    let (name, img) = (m.name(), m.render(&half, &packed));
    let row = &img[50 * 200..51 * 200];
    let lit: Vec<usize> = (0..200).filter(|&x| row[x][0] > 0.5).collect();
    assert!(!lit.is_empty(), "{name}: nothing left");
    let last = *lit.last().unwrap();
    // The slab fills the middle 80 % of the row; the plane halves it.
    assert!(last < 110 && last > 80, "{name}: kept up to x = {last}");
    assert!(
        ((last + 1)..200).all(|x| row[x][0] == 0.0),
        "{name}: the cut half shows"
    );
    // A plane through the middle of a voxel, across the rays: of the 12 samples a ray
    // takes down the 6-voxel slab (2 a voxel, jitter off), the 5 below z = 0.15 mm remain,
    // one of them in the voxel the plane cuts. Opacity is white's 0.9 per 0.24 mm.
    let mut s = spec(64, 48, top());
    (s.jitter, s.clip_plane) = (false, Some(([0.0, 0.0, 1.0], 0.15)));
    let (cut, packed) = scene(&v, &white(0.9), &s);
    let img = m.render(&cut, &packed);
    let sigma = sigma_from_opacity(0.9, 0.24);
    let want = |samples: f64| 1.0 - (-sigma * 0.03 * samples).exp();
    let got = img[24 * 64 + 32][0] as f64;
    assert!(
        (got - want(5.0)).abs() < 2e-3,
        "{name}: {got}, not {} (4 samples give {})",
        want(5.0),
        want(4.0)
    );
}

fn slab_transmission_does_not_depend_on_the_step(m: &Marcher) {
    // Opacity is per 0.24 mm of ray whatever the sampling step: a uniform slab of thickness
    // L transmits exp(-sigma L) at every step fraction and layer spacing. Jitter is off so
    // that L / step samples fall inside the slab exactly.
    let opacity = 0.3;
    let sigma = sigma_from_opacity(opacity, 0.24);
    for (dz, nz) in [(0.06, 10usize), (0.04, 12)] {
        let mut v = volume([20, 20, nz], |_, _, _| 0.05);
        v.voxel_mm[2] = dz;
        let l = dz * nz as f64;
        let want = 1.0 - (-sigma * l).exp();
        for fraction in [0.1, 0.25, 0.5] {
            let mut s = spec(64, 48, top());
            s.step_fraction = fraction;
            s.jitter = false;
            let (scene, packed) = scene(&v, &white(opacity), &s);
            let step = scene.params.voxel[3] as f64;
            assert!((step - fraction).abs() < 1e-7, "step {step} of a voxel");
            let (name, img) = (m.name(), m.render(&scene, &packed));
            let c = img[24 * 64 + 28][0] as f64;
            assert!(
                (c - want).abs() < 2e-4,
                "{name}: {dz} mm layers, step {fraction} voxel: {c} vs 1 - exp(-sigma L) = {want}"
            );
        }
    }
    // Seen from the front, a ray crosses 0.24 mm voxels along y: the step is a fraction of
    // those (4x the top view's), and the slab still transmits exp(-sigma L).
    let opacity = 0.02;
    let sigma = sigma_from_opacity(opacity, 0.24);
    let v = volume([20, 20, 10], |_, _, _| 0.05);
    let want = 1.0 - (-sigma * 20.0 * 0.24).exp();
    for fraction in [0.1, 0.25, 0.5] {
        let mut s = spec(64, 48, CameraSpec::view("front").unwrap());
        s.step_fraction = fraction;
        s.jitter = false;
        let (scene, packed) = scene(&v, &white(opacity), &s);
        let (name, img) = (m.name(), m.render(&scene, &packed));
        let c = img[24 * 64 + 32][0] as f64;
        assert!(
            (c - want).abs() < 2e-4,
            "{name}: front view, step {fraction} voxel: {c} vs 1 - exp(-sigma L) = {want}"
        );
    }
}

/// Pages of side 8 over a 20 x 20 x 10 volume, checkered between full resolution and a
/// level coarser, one page missing; page p holds a slab 2 + p layers thick (no data
/// above). Through every page its slab transmits exp(-sigma L), and through the missing
/// page nothing is drawn.
fn a_paged_slab_transmits_exp_minus_sigma_l_through_every_page(m: &Marcher) {
    let opacity = 0.3;
    let (side, grid) = (8usize, [3usize, 3, 1]);
    let mut entries = Vec::new();
    let mut pool = Vec::new();
    for p in 0..9 {
        let d = (p % 2) as u32;
        entries.push(if p == 4 {
            NO_PAGE
        } else {
            PageTable::entry(d, pool.len())
        });
        let s = side >> d;
        for lk in 0..16 {
            let v = if lk < 2 + p { 0.05 } else { f32::NAN };
            pool.extend(std::iter::repeat_n(v, s * s));
        }
    }
    let table = PageTable {
        side: side as u32,
        grid: grid.map(|g| g as u32),
        offset: [0, 0],
        entries,
    };
    let packed = Packed::paged([20, 20, 10], &pool, &[], table, Quantizer::HEIGHTS);
    let tf = white(opacity);
    let lut = tf.lut(&Quantizer::HEIGHTS);
    let (w, h) = (64u32, 48u32);
    let scene = Scene::build(
        &packed,
        [0.0; 3],
        [0.24, 0.24, 0.06],
        lut,
        &spec(w, h, top()),
    );
    let sigma = sigma_from_opacity(opacity, 0.24);
    let img = m.render(&scene, &packed);
    let p = &scene.params;
    let (mut lit, mut dark) = (0, 0);
    for py in 0..h {
        for px in 0..w {
            // Where the pixel's straight-down ray crosses the slab, in voxels.
            let u = (px as f32 + 0.5) / w as f32 * 2.0 - 1.0;
            let v = 1.0 - (py as f32 + 0.5) / h as f32 * 2.0;
            let x = p.cam_origin[0]
                + p.cam_right[0] * u * p.cam_right[3]
                + p.cam_up[0] * v * p.cam_up[3];
            let y = p.cam_origin[1]
                + p.cam_right[1] * u * p.cam_right[3]
                + p.cam_up[1] * v * p.cam_up[3];
            let (i, j) = (x / 0.24, y / 0.24);
            let inside = |c: f32| c > 0.5 && c < 19.5;
            let near_edge = |c: f32| (c / 8.0 - (c / 8.0).round()).abs() * 8.0 < 0.5;
            if !inside(i) || !inside(j) || near_edge(i) || near_edge(j) {
                continue;
            }
            let c = img[(py * w + px) as usize][0] as f64;
            let page = (j as usize / 8) * 3 + i as usize / 8;
            let want = 1.0 - (-sigma * (2 + page) as f64 * 0.06).exp();
            if page == 4 {
                assert!(
                    c.abs() < 1e-6,
                    "{}: the missing page shows {c} at ({i}, {j})",
                    m.name()
                );
                dark += 1;
            } else {
                assert!(
                    (c - want).abs() < 2e-4,
                    "{}: {c} vs {want} at ({i}, {j})",
                    m.name()
                );
                lit += 1;
            }
        }
    }
    assert!(
        lit > 200 && dark > 20,
        "{lit} lit and {dark} dark pixels checked"
    );
}

#[test]
fn the_march_counts_its_samples_visible_samples_and_jumps() {
    // Straight down through a uniform slab 10 voxels deep at half a voxel a step: 20
    // samples a ray that enters it, all visible, in 10 runs of 2 in one voxel, nothing to
    // jump.
    let v = volume([20, 20, 10], |_, _, _| 0.05);
    let (slab, packed) = scene(&v, &white(0.3), &spec(64, 48, top()));
    let lit = cpu::render(&slab, &packed)
        .iter()
        .filter(|c| c[0] > 0.0)
        .count() as u64;
    assert!(lit > 100, "{lit} rays enter the slab");
    let n = cpu::count(&slab, &packed);
    assert_eq!(
        (n.samples, n.visible, n.runs, n.visible_runs, n.jumps),
        (20 * lit, 20 * lit, 10 * lit, 10 * lit, 0)
    );
    // Half of it hidden: the skipping grid jumps the hidden half and loses no visible
    // sample; brute force samples all of it. The rays lean a tenth of a degree towards +x
    // or -x, so that every ray runs one way along x (straight down, rounding picks it).
    let full = v;
    let v = volume([20, 20, 10], |i, _, _| if i < 10 { 0.0 } else { 0.05 });
    let tf = TransferSpec {
        hidden_band_um: Some([0.0, 30.0]),
        opacity: 0.3,
        ..TransferSpec::default()
    };
    for (azimuth, toward_x) in [(180.0, 1), (0.0, -1)] {
        let camera = CameraSpec {
            azimuth_deg: azimuth,
            elevation_deg: 89.9,
            ..top()
        };
        let (uniform, packed) = scene(&full, &white(0.3), &spec(64, 48, camera));
        let lit = cpu::render(&uniform, &packed)
            .iter()
            .filter(|c| c[0] > 0.0)
            .count() as u64;
        let mut s = spec(64, 48, camera);
        s.skipping = Skipping::Off;
        let (brute, packed) = scene(&v, &tf, &s);
        s.skipping = Skipping::Grid;
        let (grid, _) = scene(&v, &tf, &s);
        assert_eq!((grid.toward[0], grid.toward[2]), (toward_x, -1));
        let (b, g) = (cpu::count(&brute, &packed), cpu::count(&grid, &packed));
        assert_eq!(g.visible, b.visible);
        assert!(b.visible * 2 >= b.samples - 2 * lit && b.visible * 2 <= b.samples + 2 * lit);
        assert_eq!(g.samples, g.visible, "a sample in a hidden brick");
        let hidden = lit as f64 / 2.0;
        let per_ray = g.jumps as f64 / hidden;
        if toward_x == 1 {
            // Towards the visible half, rays cross the hidden one in 1 to 3 jumps: one
            // from the 3 brick columns 3 to 5 bricks from the visible half (each clears
            // the slab's 3 bricks of depth), 2 and 3 from the columns 2 and 1 brick away,
            // 1.6 on average.
            assert!(
                (1.5..=1.7).contains(&per_ray),
                "{} jumps for {hidden} rays",
                g.jumps
            );
        } else {
            // Away from it, nothing occupied lies ahead: one jump each.
            assert!(
                (0.97..=1.03).contains(&per_ray),
                "{} jumps for {hidden} rays",
                g.jumps
            );
        }
    }
}
