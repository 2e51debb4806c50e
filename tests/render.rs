//! Renders of the synthetic sample: golden images per preset (CPU reference), GPU against
//! CPU on every preset, and the render command's errors. Tests named `gpu_*` need an adapter:
//! they are ignored unless asked for (`STEREOCT_REQUIRE_GPU=1 bash tests/run.sh`), and then
//! fail without one.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use stereoct_engine::figures::compare;
use stereoct_engine::render::lod::{LevelChoice, Reading};
use stereoct_engine::render::volume::Volume;
use stereoct_engine::render::{self, Backend, FrameInfo, Marcher, Preset, RenderSpec};
use stereoct_ingest::store::Channel;
use stereoct_ingest::store::Store;

mod common;
use common::run;

/// One small sample store shared by the tests of this file.
fn sample() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| common::synth_store("render-sample", 6, 1))
}

fn spec(preset: Preset, backend: Backend) -> RenderSpec {
    RenderSpec {
        size: [320, 240],
        backend,
        ..preset.spec()
    }
}

fn frame(store: &Store, spec: &RenderSpec, m: &Marcher) -> Vec<u8> {
    let info = FrameInfo {
        build_name: "sample".into(),
        spread: Some(([1.0, 0.0], "+X".into())),
    };
    render::render_store(store, spec, m, &info).unwrap().rgba
}

fn failures() -> PathBuf {
    std::env::temp_dir().join("stereoct-test-failures")
}

/// Golden images were made by the CPU reference on this kind of machine
/// (`STEREOCT_BLESS=1 cargo test --release --test render golden`); bounded by 2 levels a
/// channel on at most 0.5 % of the pixels, which allows for libm differences in exp().
#[test]
fn golden_images_per_preset() {
    let store = Store::open(sample()).unwrap();
    let bless = std::env::var("STEREOCT_BLESS").is_ok_and(|v| v == "1");
    let golden_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden");
    for preset in Preset::ALL {
        let got = frame(&store, &spec(preset, Backend::Cpu), &Marcher::Cpu);
        let path = golden_dir.join(format!("{}.png", preset.name()));
        if bless {
            image::RgbaImage::from_raw(320, 240, got.clone())
                .unwrap()
                .save(&path)
                .unwrap();
        }
        let want = image::open(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
            .to_rgba8()
            .into_raw();
        let r = compare::check(
            &want,
            &got,
            320,
            240,
            2,
            0.005,
            &failures().join(format!("golden-{}.png", preset.name())),
        );
        assert!(r.is_ok(), "{}: {}", preset.name(), r.unwrap_err());
        // Not a blank frame: the volume covers a good part of it.
        let bg = &got[..4];
        let drawn = got.chunks_exact(4).filter(|p| p != &bg).count();
        assert!(
            drawn > 320 * 240 / 10,
            "{}: only {drawn} pixels drawn",
            preset.name()
        );
    }
}

fn require_gpu() -> Marcher {
    Marcher::open(Backend::Gpu).unwrap_or_else(|e| panic!("a GPU test needs an adapter: {e}"))
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_matches_cpu_on_every_preset() {
    let gpu = require_gpu();
    let store = Store::open(sample()).unwrap();
    for preset in Preset::ALL {
        let cpu = frame(&store, &spec(preset, Backend::Cpu), &Marcher::Cpu);
        let g = frame(&store, &spec(preset, Backend::Gpu), &gpu);
        // f32 on both sides; exp() and fused multiply-adds differ in the last bits, which
        // moves a pixel by a level at most, on a handful of pixels.
        let r = compare::check(
            &cpu,
            &g,
            320,
            240,
            3,
            0.002,
            &failures().join(format!("gpu-{}.png", preset.name())),
        );
        assert!(
            r.is_ok(),
            "{} on {}: {}",
            preset.name(),
            gpu.describe(),
            r.unwrap_err()
        );
    }
}

/// A level's volume is the store's level: values as stored, voxels 2^l grid spacings wide,
/// and the same lower corner as level 0 (a coarse node is centred on its block).
#[test]
fn a_volume_read_at_a_level_is_that_level_of_the_store() {
    let store = Store::open(sample()).unwrap();
    let c = Channel::Thickness;
    let full = Volume::from_store(&store, c, (1, 6), None, false, 0).unwrap();
    for level in [1, 2] {
        let v = Volume::from_store(&store, c, (1, 6), None, true, level).unwrap();
        let stored = store.read_volume_level(c, level, (1, 6)).unwrap();
        let g = store.level_grid(level).unwrap();
        assert_eq!(v.dims, [g.nx, g.ny, 6]);
        assert_eq!(v.level, level);
        assert_eq!(v.values.len(), stored.values.len());
        let same = v.values.iter().zip(&stored.values);
        assert!(same.clone().all(|(a, b)| a.to_bits() == b.to_bits()));
        assert_eq!(v.voxel_mm[0], full.voxel_mm[0] * f64::from(1 << level));
        assert_eq!(v.voxel_mm[2], full.voxel_mm[2]);
        for axis in 0..3 {
            assert!((v.box_min_mm[axis] - full.box_min_mm[axis]).abs() < 1e-9);
        }
        assert_eq!(v.geometry.len(), v.values.len());
    }
}

/// Over its memory budget a volume is marched in pages at mixed levels (tests/pages.rs
/// has their frames), the finest that fit; `auto` goes no finer than the image shows: the
/// coarsest level whose nodes are no larger than a pixel.
#[test]
fn a_volume_over_the_budget_renders_from_coarser_levels() {
    let store = Store::open(sample()).unwrap();
    let full = RenderSpec {
        geometry: render::GeometrySpec {
            overlay: false,
            ..Preset::Enhanced.spec().geometry
        },
        ..spec(Preset::Enhanced, Backend::Cpu)
    };
    // Level 0 is 425 x 316 x 6 x 2 bytes = 1.54 MiB, level 1 213 x 158 x 6 x 2 = 0.39 MiB.
    let with = |f: &dyn Fn(&mut RenderSpec)| {
        let mut s = full.clone();
        f(&mut s);
        s
    };
    let tight = with(&|s| s.gpu_memory_mb = 1);
    let reading = |s: &RenderSpec| render::reading_for(&store, s).unwrap();
    assert_eq!(reading(&full), Reading::Whole(0));
    assert_eq!(reading(&with(&|s| s.gpu_memory_mb = 2)), Reading::Whole(0));
    assert_eq!(reading(&tight).levels(), [0, 1]);
    let mut wants = Vec::new();
    for size in [[1600, 1200], [320, 240], [200, 150], [64, 48]] {
        let sized = with(&|s| s.size = size);
        let px = render::load(&store, &sized)
            .unwrap()
            .scene
            .framing
            .mm_per_px;
        let want = ((px / 0.24).log2().floor().max(0.0) as usize).min(2);
        let auto = with(&|s| {
            s.level = LevelChoice::Auto;
            s.size = size;
        });
        assert_eq!(
            reading(&auto),
            Reading::Whole(want),
            "{size:?}: {px} mm a pixel"
        );
        assert_eq!(reading(&sized), Reading::Whole(0));
        wants.push(want);
    }
    assert_eq!((wants[0], wants[3]), (0, 2), "{wants:?}");
    let coarse = frame(&store, &tight, &Marcher::Cpu);
    let at1 = with(&|s| s.level = LevelChoice::At(1));
    assert_ne!(coarse, frame(&store, &at1, &Marcher::Cpu));
    assert_ne!(coarse, frame(&store, &full, &Marcher::Cpu));
    // A level over the budget, or past the last, is refused.
    let err = |s: &RenderSpec| render::reading_for(&store, s).unwrap_err().to_string();
    let over = err(&with(&|s| {
        s.level = LevelChoice::At(0);
        s.gpu_memory_mb = 1;
    }));
    assert!(
        over.contains("level 0") && over.contains("2 MB") && over.contains("1 MB"),
        "{over}"
    );
    assert!(err(&with(&|s| s.level = LevelChoice::At(3))).contains("levels 0 to 2"));
    assert!(err(&with(&|s| s.gpu_memory_mb = 0)).contains("gpu_memory_mb"));
}

/// The frame of `spec` from a volume loaded while `backend` opened.
fn frame_opening(store: &Store, spec: &RenderSpec, backend: Backend) -> Vec<u8> {
    let tiles = render::pages::TileCache::new(render::pages::TileCache::DEFAULT_BUDGET);
    let (m, prepared) = Marcher::open_loading(backend, store, spec, &tiles).unwrap();
    let info = FrameInfo {
        build_name: "sample".into(),
        spread: Some(([1.0, 0.0], "+X".into())),
    };
    render::finish(&m, spec, &prepared, &info).unwrap().rgba
}

/// The volume loaded while the backend opens is the spec's: its level and its pages.
#[test]
fn a_volume_loaded_while_the_backend_opens_is_the_one_the_spec_reads() {
    let store = Store::open(sample()).unwrap();
    for s in [
        spec(Preset::Enhanced, Backend::Cpu),
        RenderSpec {
            level: LevelChoice::At(1),
            ..spec(Preset::Enhanced, Backend::Cpu)
        },
        RenderSpec {
            gpu_memory_mb: 1,
            ..spec(Preset::Enhanced, Backend::Cpu)
        },
    ] {
        let want = frame(&store, &s, &Marcher::Cpu);
        assert_eq!(
            frame_opening(&store, &s, Backend::Cpu),
            want,
            "{:?}",
            s.level
        );
    }
}

#[test]
fn render_level_flags_choose_and_report_the_level() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.png");
    let store = sample().to_str().unwrap();
    let args = |extra: &[&str]| {
        let mut v = vec!["render", store, "--out", out.to_str().unwrap()];
        v.extend_from_slice(&["--size", "64x48", "--backend", "cpu", "--json"]);
        v.extend_from_slice(extra);
        run(&v)
    };
    let level = |extra: &[&str]| {
        let (code, stdout, stderr) = args(extra);
        assert_eq!(code, 0, "{extra:?}: {stderr}");
        serde_json::from_str::<serde_json::Value>(&stdout).unwrap()["levels"].clone()
    };
    assert_eq!(level(&[]), serde_json::json!([0, 0]));
    assert_eq!(level(&["--gpu-memory-mb", "1"]), serde_json::json!([0, 1]));
    // A paged frame counts its pages a level: 7 x 5 pages of one slab.
    let (code, stdout, stderr) = args(&["--gpu-memory-mb", "1"]);
    assert_eq!(code, 0, "{stderr}");
    let pages = &serde_json::from_str::<serde_json::Value>(&stdout).unwrap()["pages"];
    let count = |l: &str| pages[l].as_u64().unwrap();
    assert!(
        count("0") > 0 && count("1") > 0 && count("0") + count("1") == 35,
        "{pages}"
    );
    assert_eq!(level(&["--level", "2"]), serde_json::json!([2, 2]));
    assert_eq!(level(&["--level", "auto"]), serde_json::json!([2, 2]));
    for (bad, want) in [
        (&["--level", "3"][..], "levels 0 to 2"),
        (
            &["--level", "0", "--gpu-memory-mb", "1"],
            "over the render's memory budget",
        ),
        (
            &["--level", "coarse"],
            "expected fit, auto or a level number",
        ),
        (&["--gpu-memory-mb", "0"], "--gpu-memory-mb"),
    ] {
        let (code, _, stderr) = args(bad);
        assert_eq!(code, 2, "{bad:?}: {stderr}");
        assert!(stderr.contains(want), "{bad:?}: {stderr}");
    }
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_matches_cpu_at_a_coarser_level_and_caps_the_budget_at_its_buffer() {
    let gpu = require_gpu();
    let store = Store::open(sample()).unwrap();
    let at = |backend| RenderSpec {
        level: LevelChoice::At(1),
        ..spec(Preset::Enhanced, backend)
    };
    let cpu = frame(&store, &at(Backend::Cpu), &Marcher::Cpu);
    let g = frame(&store, &at(Backend::Gpu), &gpu);
    let r = compare::check(
        &cpu,
        &g,
        320,
        240,
        3,
        0.002,
        &failures().join("gpu-level1.png"),
    );
    assert!(
        r.is_ok(),
        "level 1 on {}: {}",
        gpu.describe(),
        r.unwrap_err()
    );
    let Marcher::Gpu(ctx) = &gpu else {
        unreachable!("require_gpu opens a GPU")
    };
    let huge = RenderSpec {
        gpu_memory_mb: 1 << 20,
        ..at(Backend::Gpu)
    };
    let capped = gpu.within_limits(&huge).gpu_memory_mb;
    assert_eq!(capped, (ctx.max_buffer_bytes() >> 20).min(1 << 20));
    // The same frame when the volume loads while the GPU opens, at the capped budget.
    assert_eq!(
        frame_opening(&store, &huge, Backend::Gpu),
        frame(&store, &huge, &gpu)
    );
    assert_eq!(Marcher::Cpu.within_limits(&huge).gpu_memory_mb, 1 << 20);
}

#[test]
fn render_command_writes_pngs_and_rejects_bad_requests() {
    let s = sample().to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("a.png");
    let o = out.to_str().unwrap();
    let (c, text, e) = run(&[
        "render",
        s,
        "--preset",
        "thickness",
        "--size",
        "200x150",
        "--backend",
        "cpu",
        "--out",
        o,
        "--json",
    ]);
    assert_eq!(c, 0, "{e}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["backend"], "cpu reference");
    let img = image::open(&out).unwrap();
    assert_eq!((img.width(), img.height()), (200, 150));
    // A hidden band narrower than the uncertainty (+-6 um here) is worth a warning.
    let (c, _, e) = run(&[
        "render",
        s,
        "--size",
        "64x48",
        "--backend",
        "cpu",
        "--threshold-um",
        "4",
        "--out",
        o,
    ]);
    assert_eq!(c, 0, "{e}");
    assert!(
        e.contains("narrower than the measurement uncertainty"),
        "{e}"
    );
    let (_, _, e) = run(&[
        "render",
        s,
        "--size",
        "64x48",
        "--backend",
        "cpu",
        "--threshold-um",
        "30",
        "--out",
        o,
    ]);
    assert!(!e.contains("narrower"), "{e}");
    // Turntable: N numbered frames.
    let (c, _, e) = run(&[
        "render",
        s,
        "--size",
        "64x48",
        "--backend",
        "cpu",
        "--turntable",
        "3",
        "--no-annotate",
        "--out",
        o,
    ]);
    assert_eq!(c, 0, "{e}");
    let frames: Vec<Vec<u8>> = (0..3)
        .map(|k| std::fs::read(dir.path().join(format!("a-{k:03}.png"))).unwrap())
        .collect();
    // The camera turns between frames; frame 0 is the plain render at the start azimuth,
    // a third of a turn on is the plain render there.
    assert!(frames[0] != frames[1] && frames[1] != frames[2]);
    let single = dir.path().join("single.png");
    for (k, azimuth) in [(0, "-60"), (1, "60")] {
        let (c, _, e) = run(&[
            "render",
            s,
            "--size",
            "64x48",
            "--backend",
            "cpu",
            "--azimuth",
            azimuth,
            "--no-annotate",
            "--out",
            single.to_str().unwrap(),
        ]);
        assert_eq!(c, 0, "{e}");
        assert!(
            std::fs::read(&single).unwrap() == frames[k],
            "turntable frame {k}"
        );
    }
    // A spec file with a typo names its line.
    let spec = dir.path().join("s.toml");
    std::fs::write(
        &spec,
        "preset = \"enhanced\"\nsize = [64, 48]\n[transfer]\nopacty = 0.5\n",
    )
    .unwrap();
    let (c, _, e) = run(&["render", s, "--spec", spec.to_str().unwrap(), "--out", o]);
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("s.toml:4:1: unknown field `opacty`"), "{e}");
    // A bad value names its line and column in the user's file.
    std::fs::write(&spec, "preset = \"raw\"\n\nskipping = \"fast\"\n").unwrap();
    let (c, _, e) = run(&["render", s, "--spec", spec.to_str().unwrap(), "--out", o]);
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("s.toml:3:12: invalid value: string \"fast\""),
        "{e}"
    );
    for (args, code, needle) in [
        (vec!["--channel", "nope"], 2, "unknown channel"),
        (vec!["--preset", "fancy"], 2, "unknown preset"),
        (vec!["--layers", "3..40"], 2, "layer 7 is not in the store"),
        (vec!["--view", "diagonal"], 2, "unknown view"),
        (vec!["--colormap", "rainbow"], 2, "unknown colormap"),
        (vec!["--size", "10x10"], 2, "16-8192"),
    ] {
        let mut a = vec!["render", s, "--backend", "cpu", "--out", o];
        a.extend(args.iter());
        let (c, _, e) = run(&a);
        assert_eq!(c, code, "{args:?}: {e}");
        assert!(e.contains(needle), "{args:?}: {e}");
    }
    let (c, _, e) = run(&["render", dir.path().to_str().unwrap(), "--out", o]);
    assert_eq!(c, 1);
    assert!(e.contains("not a stereoct store"), "{e}");
}

#[test]
fn sample_specs_parse() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let text = std::fs::read_to_string(&p).unwrap();
            let s = RenderSpec::from_toml(&text, &p).unwrap_or_else(|e| panic!("{e}"));
            s.channel().unwrap();
            n += 1;
        }
    }
    assert!(n >= 3, "{n} sample specs");
}

#[test]
fn render_refuses_non_finite_and_absurd_numbers() {
    let s = sample().to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.png");
    let o = out.to_str().unwrap();
    for (flag, value) in [
        ("--azimuth", "nan"),
        ("--azimuth", "inf"),
        ("--elevation", "nan"),
        ("--elevation", "-inf"),
        ("--elevation", "90.5"),
        ("--zoom", "nan"),
        ("--zoom", "0"),
        ("--zoom", "1e30"),
        ("--z-exaggeration", "1e30"),
        ("--z-exaggeration", "nan"),
        ("--threshold-um", "nan"),
        ("--threshold-um", "-5"),
        ("--target-mm", "1,2"),
        ("--target-mm", "1,nan,2"),
        ("--target-mm", "1,2,1e9"),
    ] {
        let (c, _, e) = run(&[
            "render",
            s,
            "--backend",
            "cpu",
            "--size",
            "64x48",
            flag,
            value,
            "--out",
            o,
        ]);
        assert_eq!(c, 2, "{flag} {value}: {e}");
        assert!(e.contains(flag), "{flag} {value}: {e}");
        assert!(!out.exists(), "{flag} {value} wrote an image");
    }
    // The same check holds for spec files (TOML reads nan and inf).
    let spec = dir.path().join("s.toml");
    std::fs::write(&spec, "size = [64, 48]\n[camera]\nazimuth_deg = nan\n").unwrap();
    let (c, _, e) = run(&["render", s, "--spec", spec.to_str().unwrap(), "--out", o]);
    assert_eq!(c, 2, "{e}");
    assert!(e.contains("camera.azimuth_deg"), "{e}");
    // A benchmark of no frames.
    let (c, _, e) = run(&["render", s, "--bench", "--frames", "0"]);
    assert_eq!(c, 2, "{e}");
    assert!(e.contains("--frames"), "{e}");
    // A crop beside the grid names the grid's extent (a 6-layer sample: 425 x 316 nodes).
    let (c, _, e) = run(&[
        "render",
        s,
        "--backend",
        "cpu",
        "--size",
        "64x48",
        "--crop-mm",
        "500,600,500,600",
        "--out",
        o,
    ]);
    assert_eq!(c, 2, "{e}");
    assert!(
        e.contains("x 500..600, y 500..600 mm holds no grid node")
            && e.contains("the grid spans x"),
        "{e}"
    );
    assert!(!e.contains("Some(") && !e.contains("[500.0"), "{e}");
    assert!(!out.exists());
}

#[test]
fn render_json_names_the_view_the_camera_looks_from() {
    let s = sample().to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("v.png");
    let o = o.to_str().unwrap();
    let view_of = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "render",
            s,
            "--backend",
            "cpu",
            "--size",
            "64x48",
            "--json",
            "--out",
            o,
        ];
        args.extend(extra);
        let (c, text, e) = run(&args);
        assert_eq!(c, 0, "{e}");
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["spec"].clone()
    };
    let spec = view_of(&["--view", "front"]);
    assert_eq!(spec["view"], "front");
    assert_eq!(spec["camera"]["elevation_deg"], 0.0);
    // Turned away from it, the camera is no longer that view.
    let spec = view_of(&["--view", "front", "--azimuth", "10"]);
    assert_eq!(spec["view"], serde_json::Value::Null);
    assert_eq!(spec["camera"]["azimuth_deg"], 10.0);
}

/// A turntable finishes frames on a second thread: a frame that can't be written still
/// stops the render with exit 1 naming the file, after the frames before it, and leaves no
/// partial file.
#[test]
fn a_turntable_frame_that_cannot_be_written_stops_it() {
    let s = sample().to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    // A directory where frame 1 goes: its rename into place fails.
    std::fs::create_dir(dir.path().join("t-001.png")).unwrap();
    let out = dir.path().join("t.png");
    let (c, _, e) = run(&[
        "render",
        s,
        "--size",
        "48x32",
        "--backend",
        "cpu",
        "--turntable",
        "4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("t-001.png"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|d| d.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["t-000.png", "t-001.png"], "{e}");
    image::open(dir.path().join("t-000.png")).unwrap();
}

/// The bench's steps a frame and the floor made of them (see `render --bench`).
fn check_floor(text: &str) {
    let section = |head: &str| -> Vec<Vec<String>> {
        text.lines()
            .skip_while(|l| !l.starts_with(head))
            .skip(2)
            .take_while(|l| !l.is_empty() && !l.starts_with("floor"))
            .map(|l| l.split_whitespace().map(str::to_string).collect())
            .collect()
    };
    let steps = section("steps a frame");
    assert_eq!(steps.len(), 7, "{text}");
    let num = |s: &str| -> f64 { s.parse().unwrap_or_else(|_| panic!("{s:?} in {text}")) };
    // samples, visible, runs, visible runs, jumps, lane steps
    let of = |preset: &str, skipping: &str| -> [f64; 6] {
        let r = steps
            .iter()
            .find(|r| r[0] == preset && r[1] == skipping)
            .unwrap_or_else(|| panic!("no {preset} {skipping} in {text}"));
        [2, 3, 4, 5, 6, 7].map(|i| num(&r[i]))
    };
    for preset in ["raw", "enhanced"] {
        let brute = of(preset, "brute");
        assert!(
            brute[1] > 0.0 && brute[1] <= brute[0] && brute[4] == 0.0,
            "{text}"
        );
        // At half a voxel a step, runs hold 1 to 2 samples or so (more where the ray
        // runs near a voxel's face).
        assert!(
            brute[2] < brute[0] && brute[2] * 3.0 > brute[0] && brute[3] <= brute[1],
            "{preset}: {text}"
        );
        for skipping in ["bvh", "grid"] {
            let s = of(preset, skipping);
            // Skipping takes no more samples and loses no visible one.
            assert!(
                s[0] <= brute[0] && s[1] == brute[1] && s[3] == brute[3],
                "{preset} {skipping}: {text}"
            );
        }
        if preset == "enhanced" {
            // The measured floor's spans are the grid's samples, and nothing to jump.
            let [grid, spans] = [of(preset, "grid"), of(preset, "spans")];
            assert!(
                spans[..4] == grid[..4] && spans[4] == 0.0 && grid[4] > 0.0,
                "{text}"
            );
        }
        let skippings: &[&str] = if preset == "raw" {
            &["brute", "bvh", "grid"]
        } else {
            &["brute", "bvh", "grid", "spans"]
        };
        for skipping in skippings {
            // A vector steps as often as its slowest lane: at least the mean, and on
            // neighbouring rays not much more.
            let [.., runs, _, jumps, lanes] = of(preset, skipping);
            let ratio = lanes / (runs + jumps);
            assert!(
                (1.0..1.5).contains(&ratio),
                "{preset} {skipping}: {ratio}: {text}"
            );
        }
    }
    // The floor: the brute raw march's rate applied to each preset's visible samples.
    let floor = section("floor:");
    let cpu: Vec<&Vec<String>> = floor.iter().filter(|r| r[0] == "cpu").collect();
    assert_eq!(cpu.len(), 2, "{text}");
    for r in cpu {
        let [rate, floor_ms, fastest, ratio] = [1, 3, 4, 5].map(|i| num(&r[i]));
        let visible = of(&r[2], "brute")[1];
        // Each printed figure is rounded: the rate to 0.05, the times to 0.005 ms.
        let want = visible / (rate * 1000.0);
        assert!(
            (floor_ms - want).abs() <= 0.005 + want * 0.06 / rate,
            "{r:?}: {visible} visible at {rate} M/s: {text}"
        );
        let q = fastest / floor_ms;
        let slack = q * (0.005 / fastest + 0.005 / floor_ms) + 0.005;
        assert!((ratio - q).abs() <= slack, "{r:?}: {text}");
    }
    // The measured floor: the spans' march, and the grid's against it, from the first
    // table's medians (printed there to 0.1 ms).
    let measured: Vec<Vec<String>> = text
        .lines()
        .skip_while(|l| !l.starts_with("measured floor:"))
        .skip(2)
        .take_while(|l| !l.is_empty())
        .map(|l| l.split_whitespace().map(str::to_string).collect())
        .collect();
    let median_of = |skipping: &str, backend: &str| -> f64 {
        let row = text
            .lines()
            .find(|l| l.split_whitespace().take(2).eq(["enhanced", skipping]))
            .unwrap_or_else(|| panic!("no enhanced {skipping} in {text}"));
        let cells: Vec<&str> = row.split("  ").filter(|c| c.contains(" / ")).collect();
        let cell = if backend == "cpu" {
            cells.last()
        } else {
            cells.first()
        };
        num(cell.unwrap().split(" / ").nth(1).unwrap().trim())
    };
    assert!(measured.iter().any(|r| r[0] == "cpu"), "{text}");
    for r in &measured {
        assert_eq!(r[1], "enhanced", "{text}");
        let [floor_ms, grid_ms, ratio] = [2, 3, 4].map(|i| num(&r[i]));
        assert!(
            (floor_ms - median_of("spans", &r[0])).abs() <= 0.055,
            "{r:?}: {text}"
        );
        assert!(
            (grid_ms - median_of("grid", &r[0])).abs() <= 0.055,
            "{r:?}: {text}"
        );
        let q = grid_ms / floor_ms;
        assert!((ratio - q).abs() <= q * 0.01 + 0.005, "{r:?}: {text}");
    }
}

#[test]
fn render_bench_interleaves_cases_and_reports_their_spread() {
    let s = sample().to_str().unwrap();
    let (c, text, e) = run(&["render", s, "--bench", "--frames", "3", "--size", "320x240"]);
    assert_eq!(c, 0, "{e}");
    assert!(
        text.contains("3 frames a case, cases interleaved; ms/frame as min / median / max"),
        "{text}"
    );
    let rows: Vec<&str> = text
        .lines()
        .take_while(|l| !l.is_empty())
        .filter(|l| l.starts_with("raw ") || l.starts_with("enhanced "))
        .collect();
    assert_eq!(rows.len(), 7, "{text}");
    check_floor(&text);
    let cached = text
        .lines()
        .find(|l| l.starts_with("volume read, quantised and made a scene"))
        .unwrap_or_else(|| panic!("no cache line in {text}"));
    let spreads: Vec<Vec<f64>> = cached
        .split(": from the store ")
        .nth(1)
        .unwrap_or_else(|| panic!("{cached}"))
        .split(", from the packed-volume cache ")
        .map(|c| c.split(" / ").map(|x| x.trim().parse().unwrap()).collect())
        .collect();
    assert!(
        spreads.len() == 2
            && spreads
                .iter()
                .all(|v| v.len() == 3 && v[0] <= v[1] && v[1] <= v[2]),
        "{cached}"
    );
    for r in rows {
        // The CPU column: three numbers, in order.
        let cells: Vec<&str> = r.split("  ").filter(|c| c.contains(" / ")).collect();
        let cpu = cells.last().unwrap_or_else(|| panic!("no spread in {r:?}"));
        let v: Vec<f64> = cpu
            .split(" / ")
            .map(|x| x.trim().parse().unwrap())
            .collect();
        assert!(v.len() == 3 && v[0] <= v[1] && v[1] <= v[2], "{r}");
    }
    // The frame budget: every stage in order, then the total; the first frame pays for
    // the load and the march, a further frame only for the march and after.
    assert!(text.contains("frame budget: unfused"), "{text}");
    let budget: Vec<&str> = text
        .lines()
        .skip_while(|l| !l.starts_with("frame budget"))
        .skip(2)
        .take_while(|l| !l.is_empty())
        .collect();
    let stages = [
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
        "total",
    ];
    assert_eq!(budget.len(), stages.len(), "{text}");
    let spreads = |line: &str| -> Vec<[f64; 3]> {
        line.split("  ")
            .filter(|c| c.contains(" / "))
            .map(|c| {
                let v: Vec<f64> = c.split(" / ").map(|x| x.trim().parse().unwrap()).collect();
                assert!(v.len() == 3 && v[0] <= v[1] && v[1] <= v[2], "{line}");
                [v[0], v[1], v[2]]
            })
            .collect()
    };
    for (line, stage) in budget.iter().zip(stages) {
        assert!(line.starts_with(stage), "{line} is not {stage}");
        // First and next frame per backend; the CPU's pair comes last.
        let cells = spreads(line);
        assert!(cells.len() == 2 || cells.len() == 4, "{line}");
        let [cpu_first, cpu_next] = [cells[cells.len() - 2], cells[cells.len() - 1]];
        // Stages of a tiny frame can print as 0.0 ms in a release build; the zeros that
        // must be exact are the stages a CPU frame or a further frame does not have.
        match stage {
            "load" | "quantise" | "scene" => assert!(cpu_next == [0.0; 3], "{line}"),
            "gpu start" | "upload" | "pipeline" | "read-back" => {
                assert!(cpu_first == [0.0; 3] && cpu_next == [0.0; 3], "{line}")
            }
            "total" => assert!(cpu_first[0] > 0.0 && cpu_next[0] > 0.0, "{line}"),
            _ => {}
        }
    }
}

/// Mesa (through libwayland) complains on stderr when XDG_RUNTIME_DIR is unset or unusable;
/// the binary points it at a private directory before it opens the GPU.
#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_render_without_xdg_runtime_dir_is_quiet() {
    let s = sample().to_str().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("g.png");
    let public = dir.path().join("public");
    std::fs::create_dir(&public).unwrap();
    let args = [
        "render",
        s,
        "--backend",
        "gpu",
        "--size",
        "64x48",
        "--out",
        o.to_str().unwrap(),
    ];
    for xdg in [None, Some(public.as_path())] {
        let mut cmd = common::bin();
        cmd.args(args);
        match xdg {
            None => cmd.env_remove("XDG_RUNTIME_DIR"),
            // Mode 0755 by default: not a private runtime directory.
            Some(p) => cmd.env("XDG_RUNTIME_DIR", p),
        };
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{xdg:?}: {stderr}");
        assert!(!stderr.contains("XDG_RUNTIME_DIR"), "{xdg:?}: {stderr}");
    }
}

/// `render` with the packed-volume cache in `cache` (or as `env` says), to `out`.
fn render_cached(cache: &Path, out: &Path, env: &[(&str, &str)]) -> std::process::Command {
    let mut c = common::bin();
    c.env_remove("STEREOCT_CACHE")
        .env("STEREOCT_CACHE_DIR", cache)
        .envs(env.iter().copied())
        .args(["render", sample().to_str().unwrap(), "--size", "160x120"])
        .args(["--backend", "cpu", "--preset", "enhanced", "--out"])
        .arg(out);
    c
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_render_keeps_its_volume_on_disk_and_the_next_one_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (cache, png) = (dir.path().join("cache"), |k: &str| {
        dir.path().join(format!("{k}.png"))
    });
    let ok = |mut c: std::process::Command| {
        let out = c.output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ok(render_cached(&cache, &png("a"), &[]));
    let kept = files_in(&cache);
    assert!(kept.len() == 1 && kept[0].ends_with(".vol"), "{kept:?}");
    ok(render_cached(&cache, &png("b"), &[]));
    let bytes = |k: &str| std::fs::read(png(k)).unwrap();
    assert_eq!(bytes("a"), bytes("b"), "a render from the cache differs");
    assert_eq!(files_in(&cache), kept);
    // Turned off, nothing is read or written there, and the image is the same.
    std::fs::remove_dir_all(&cache).unwrap();
    ok(render_cached(
        &cache,
        &png("c"),
        &[("STEREOCT_CACHE", "off")],
    ));
    assert!(!cache.exists());
    assert_eq!(bytes("a"), bytes("c"));
    // Renders at once into an empty cache: the same image each, one whole entry.
    let children: Vec<_> = (0..4)
        .map(|k| {
            render_cached(&cache, &png(&format!("p{k}")), &[])
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    for k in 0..4 {
        assert_eq!(bytes(&format!("p{k}")), bytes("a"), "concurrent render {k}");
    }
    assert_eq!(files_in(&cache), kept, "left behind by concurrent renders");
    // A cache that cannot be written (a file where its directory would be) is passed by.
    let blocked = dir.path().join("blocked");
    std::fs::write(&blocked, b"not a directory").unwrap();
    ok(render_cached(&blocked.join("cache"), &png("d"), &[]));
    assert_eq!(bytes("a"), bytes("d"));
}
