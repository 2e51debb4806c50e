//! Paged frames: a volume cut into pages at mixed levels of the store, read through a
//! page table by both marchers. A paged frame at one level is the frame of that level read
//! whole; where the levels meet, each side renders as its level does; the GPU follows the
//! CPU reference. Tests named `gpu_*` need an adapter and are ignored unless asked for
//! (`STEREOCT_REQUIRE_GPU=1 bash tests/run.sh`).

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use stereoct_engine::figures::compare;
use stereoct_engine::render::lod::{LevelChoice, Reading};
use stereoct_engine::render::pages::{PAGE_XY, PagePlan, TileCache};
use stereoct_engine::render::scene::{CameraSpec, Projection, Skipping};
use stereoct_engine::render::volume::{Volume, crop_nodes};
use stereoct_engine::render::{
    self, Backend, FrameInfo, Marcher, Prepared, Preset, RenderSpec, cpu,
};
use stereoct_ingest::store::{Channel, NodeRect, Store};

mod common;

const LAYERS: u32 = 20;

/// A sample store of 20 layers: two slabs of pages, the second 4 layers deep.
fn sample() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| common::synth_store("pages", LAYERS, 5))
}

/// The enhanced preset with the part mask overlaid, so pages carry both.
fn spec(camera: CameraSpec, skipping: Skipping) -> RenderSpec {
    let base = Preset::Enhanced.spec();
    RenderSpec {
        size: [240, 180],
        backend: Backend::Cpu,
        camera,
        view: None,
        skipping,
        geometry: render::GeometrySpec {
            overlay: true,
            opacity: 0.3,
            ..base.geometry
        },
        ..base
    }
}

fn top() -> CameraSpec {
    CameraSpec::view("top").unwrap()
}

/// Level-0 nodes of a crop (the whole grid without one).
fn rect0(store: &Store, crop: Option<[f64; 4]>) -> NodeRect {
    let [i0, i1, j0, j1] = crop_nodes(&store.header().grid, crop);
    NodeRect { i0, i1, j0, j1 }
}

/// `spec` read whole at `level`.
fn whole(store: &Store, spec: &RenderSpec, level: usize) -> Prepared {
    let v = Volume::from_store(
        store,
        Channel::Unfused,
        (1, LAYERS),
        spec.crop_mm,
        spec.geometry.overlay,
        level,
    )
    .unwrap();
    render::prepare(&v, spec, spec.camera)
}

fn paged(store: &Store, spec: &RenderSpec, plan: &PagePlan) -> Prepared {
    render::prepare_pages(store, spec, plan, &TileCache::new(64 << 20)).unwrap()
}

fn worst(a: &[[f32; 3]], b: &[[f32; 3]]) -> f32 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| (0..3).map(move |c| (x[c] - y[c]).abs()))
        .fold(0.0, f32::max)
}

/// The crop of the sample's first 424 x 316 nodes: even, so level 1 covers the same box.
fn even_crop(store: &Store) -> [f64; 4] {
    let g = store.header().grid;
    let edge = |o: f64, n: usize| o + n as f64 * g.spacing_mm;
    [
        g.origin_mm[0],
        edge(g.origin_mm[0], 424),
        g.origin_mm[1],
        edge(g.origin_mm[1], 316),
    ]
}

/// Pages all at one level hold exactly that level's voxels: the frame equals the frame
/// of the level read whole, byte for byte, with and without a crop that starts inside a
/// page (so the page offset is exercised), with the part mask overlaid.
#[test]
fn pages_at_one_level_render_as_that_level_read_whole() {
    let store = Store::open(sample()).unwrap();
    let g = store.header().grid;
    let inside = [
        g.origin_mm[0] + 37.0 * g.spacing_mm,
        g.origin_mm[0] + 301.0 * g.spacing_mm,
        g.origin_mm[1] + 70.0 * g.spacing_mm,
        g.origin_mm[1] + 200.0 * g.spacing_mm,
    ];
    for (level, crop) in [
        (0, None),
        (1, None),
        (2, None),
        (0, Some(inside)),
        (1, Some(even_crop(&store))),
    ] {
        let mut s = spec(CameraSpec::default(), Skipping::Grid);
        s.crop_mm = crop;
        let plan = PagePlan::uniform(rect0(&store, crop), (1, LAYERS), level as u8);
        let p = paged(&store, &s, &plan);
        let w = whole(&store, &s, level);
        assert!(p.packed.pages().is_some() && p.packed.has_geometry());
        assert_eq!(p.packed.dims, w.packed.dims, "level {level} {crop:?}");
        assert_eq!(p.extent, w.extent, "level {level} {crop:?}");
        let (a, b) = (
            cpu::render(&p.scene, &p.packed),
            cpu::render(&w.scene, &w.packed),
        );
        assert!(
            a == b,
            "level {level} {crop:?}: paged differs by {}",
            worst(&a, &b)
        );
        assert!(a.iter().any(|c| c[0] < 0.5), "level {level}: nothing drawn");
    }
}

/// Pages left of node 192 at level 0 and the rest at level 1, seen from the top: each
/// pixel left of the seam is the level-0 frame's, each right of it the level-1 frame's,
/// whether rays march brute force (exactly) or skip empty space (to rounding).
#[test]
fn where_levels_meet_each_side_renders_as_its_level() {
    let store = Store::open(sample()).unwrap();
    let crop = Some(even_crop(&store));
    let r = rect0(&store, crop);
    let seam = 3 * PAGE_XY;
    let mut plan = PagePlan::uniform(r, (1, LAYERS), 0);
    for (p, l) in plan.levels.iter_mut().enumerate() {
        *l = u8::from(p % plan.grid[0] >= 3);
    }
    for (skipping, tolerance) in [(Skipping::Off, 0.0), (Skipping::Grid, 1e-5)] {
        let mut s = spec(top(), skipping);
        s.crop_mm = crop;
        let m = paged(&store, &s, &plan);
        assert_eq!(m.extent.levels, [0, 1]);
        let (w0, w1) = (whole(&store, &s, 0), whole(&store, &s, 1));
        assert_eq!(m.scene.params.box_max, w1.scene.params.box_max);
        let (a, f0, f1) = (
            cpu::render(&m.scene, &m.packed),
            cpu::render(&w0.scene, &w0.packed),
            cpu::render(&w1.scene, &w1.packed),
        );
        let p = &m.scene.params;
        let (w, h) = (p.image[0] as usize, p.image[1] as usize);
        let (mut left, mut right) = (0, 0);
        for px in 0..w {
            // The world x of the column's rays (orthographic, straight down: right is +X).
            let u = (px as f32 + 0.5) / w as f32 * 2.0 - 1.0;
            let x = p.cam_origin[0] + p.cam_right[0] * u * p.cam_right[3];
            let node = (x - p.box_min[0]) / p.voxel[0];
            let want = if node < seam as f32 - 1.0 && node > 0.0 {
                left += 1;
                &f0
            } else if node > seam as f32 + 1.0 && node < r.width() as f32 {
                right += 1;
                &f1
            } else {
                continue;
            };
            for py in 0..h {
                let k = py * w + px;
                let d = worst(&a[k..k + 1], &want[k..k + 1]);
                assert!(
                    d <= tolerance,
                    "{skipping:?}: pixel ({px}, {py}) at node {node} differs by {d}"
                );
            }
        }
        assert!(
            left > 40 && right > 40,
            "{left} and {right} columns checked"
        );
        assert!(
            worst(&f0, &f1) > 0.05,
            "the levels look alike: the test shows nothing"
        );
    }
}

/// Over the budget, pages go coarse from the farthest in: the frame mixes levels 0 and 1,
/// fits the budget, is neither the level-0 nor the level-1 frame, and says so.
#[test]
fn a_volume_over_the_budget_is_paged_at_mixed_levels_within_it() {
    let store = Store::open(sample()).unwrap();
    // Level 0 whole: 425 x 316 x 20 voxels of 3 bytes, 7.7 MiB.
    let s = RenderSpec {
        gpu_memory_mb: 6,
        ..spec(CameraSpec::default(), Skipping::Grid)
    };
    let Reading::Pages(plan) = render::reading_for(&store, &s).unwrap() else {
        panic!("not paged");
    };
    assert_eq!([plan.base(), plan.coarsest()], [0, 1]);
    assert!(plan.bytes(true) <= 6 << 20);
    let p = render::load(&store, &s).unwrap();
    let (values, mask) = p.packed.words();
    assert_eq!((values.len() + mask.len()) as u64 * 4, plan.bytes(true));
    let info = FrameInfo::default();
    let (_, subtitle) = render::frame_titles(&p.extent, &s, &info);
    assert!(subtitle.contains("(levels 0-1)"), "{subtitle}");
    let framed = |s: &RenderSpec| {
        render::render_store(&store, s, &Marcher::Cpu, &info)
            .unwrap()
            .rgba
    };
    let mixed = framed(&s);
    let at = |l| RenderSpec {
        level: LevelChoice::At(l),
        gpu_memory_mb: 1024,
        ..s.clone()
    };
    assert_ne!(mixed, framed(&at(0)));
    assert_ne!(mixed, framed(&at(1)));
    // With room for level 0 the frame is level 0's.
    assert_eq!(
        render::reading_for(&store, &at(0)).unwrap(),
        Reading::Whole(0)
    );
}

/// A second read of the same pages takes every tile from the cache; a cache smaller than
/// the frame's tiles stays within its budget and reads the same pages.
#[test]
fn pages_come_from_a_bounded_tile_cache() {
    let store = Store::open(sample()).unwrap();
    let s = spec(CameraSpec::default(), Skipping::Grid);
    let mut plan = PagePlan::uniform(rect0(&store, None), (1, LAYERS), 0);
    plan.levels[0] = 1;
    let cache = TileCache::new(64 << 20);
    let a = render::prepare_pages(&store, &s, &plan, &cache).unwrap();
    let (_, misses) = cache.hits_and_misses();
    // Values and mask: 2 x 2 tiles a layer at level 0, and in the first slab (16 layers)
    // the one level-1 tile that page 0 lies in.
    assert_eq!(misses, 2 * (16 * 5 + (LAYERS as u64 - 16) * 4));
    let b = render::prepare_pages(&store, &s, &plan, &cache).unwrap();
    assert_eq!(cache.hits_and_misses().1, misses);
    assert_eq!(a.packed.words(), b.packed.words());
    let small = TileCache::new(300 << 10);
    let c = render::prepare_pages(&store, &s, &plan, &small).unwrap();
    assert!(small.bytes() <= 300 << 10);
    assert_eq!(a.packed.words(), c.packed.words());
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_follows_the_cpu_reference_through_the_page_table() {
    let store = Store::open(sample()).unwrap();
    let gpu = match Marcher::open(Backend::Gpu) {
        Ok(Marcher::Gpu(g)) => g,
        _ => panic!("a GPU test needs an adapter"),
    };
    let s = spec(CameraSpec::default(), Skipping::Grid);
    let r = rect0(&store, None);
    // One level: the GPU's paged frame is its whole frame.
    let one = paged(&store, &s, &PagePlan::uniform(r, (1, LAYERS), 1));
    let w = whole(&store, &s, 1);
    let (a, b) = (
        gpu.render(&one.scene, &one.packed).unwrap(),
        gpu.render(&w.scene, &w.packed).unwrap(),
    );
    assert!(worst(&a, &b) < 1e-6, "paged differs by {}", worst(&a, &b));
    // Mixed levels, checkered: the GPU against the CPU reference.
    let mut plan = PagePlan::uniform(r, (1, LAYERS), 0);
    for (p, l) in plan.levels.iter_mut().enumerate() {
        *l = ((p % plan.grid[0] + p / plan.grid[0]) % 3) as u8;
    }
    let m = paged(&store, &s, &plan);
    let to8 = |img: &[[f32; 3]]| render::to_rgba8(img);
    let (c, g) = (
        cpu::render(&m.scene, &m.packed),
        gpu.render(&m.scene, &m.packed).unwrap(),
    );
    let dir = std::env::temp_dir().join("stereoct-test-failures");
    let check = compare::check(
        &to8(&c),
        &to8(&g),
        240,
        180,
        3,
        0.002,
        &dir.join("gpu-pages.png"),
    );
    assert!(check.is_ok(), "{}", check.unwrap_err());
}

/// A turntable re-plans its pages when a view's footprint asks for other levels (in
/// perspective, the near side of the build turns away): every frame is the one a render
/// of that view alone gives. Turning alone keeps the pages the budget chose for the first
/// view.
#[test]
fn a_paged_turntable_follows_each_views_footprint() {
    let store = Store::open(sample()).unwrap();
    let mut s = spec(CameraSpec::default(), Skipping::Grid);
    s.level = LevelChoice::Auto;
    s.camera.projection = Projection::Perspective;
    s.camera.zoom = 4.0;
    let info = FrameInfo::default();
    let mut frames = Vec::new();
    render::render_turntable(&store, &s, &Marcher::Cpu, &info, 3, |_, f| {
        frames.push(f.rgba);
        Ok(())
    })
    .unwrap();
    let mut readings = Vec::new();
    for (k, got) in frames.iter().enumerate() {
        let mut one = s.clone();
        one.camera.azimuth_deg += 120.0 * k as f64;
        let want = render::render_store(&store, &one, &Marcher::Cpu, &info).unwrap();
        assert!(
            *got == want.rgba,
            "frame {k} differs from its view rendered alone"
        );
        readings.push(render::reading_for(&store, &one).unwrap());
    }
    assert!(
        readings.iter().all(|r| matches!(r, Reading::Pages(_))),
        "{:?}",
        readings.iter().map(Reading::levels).collect::<Vec<_>>()
    );
    assert!(!readings[0].serves(&readings[1]) || !readings[1].serves(&readings[2]));
    // Over the budget with `fit`, a turn changes which pages the budget would coarsen,
    // and the pages read for the first view still serve.
    let fit = RenderSpec {
        gpu_memory_mb: 6,
        ..spec(CameraSpec::default(), Skipping::Grid)
    };
    let mut turned = fit.clone();
    turned.camera.azimuth_deg += 120.0;
    let (a, b) = (
        render::reading_for(&store, &fit).unwrap(),
        render::reading_for(&store, &turned).unwrap(),
    );
    assert!(a != b && a.serves(&b));
}
