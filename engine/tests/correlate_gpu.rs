//! The wgpu path of a correlation's propagation waves against the CPU reference, point for
//! point, on a rendered pair at the dissertation's geometry. Ignored unless asked for
//! (`STEREOCT_REQUIRE_GPU=1 bash tests/run.sh`); then a missing adapter fails it.

#![allow(clippy::unwrap_used)]

use stereoct_engine::correlate_gpu::GpuWaves;
use stereoct_stereo::camera::{Distortion, StereoPair};
use stereoct_stereo::correlate::{CorrelateParams, Correlation, correlate_with};
use stereoct_stereo::image::GrayImage;
use stereoct_stereo::render::{RenderParams, render_pair};

const SIZE: [usize; 2] = [360, 280];

fn pair() -> StereoPair {
    StereoPair::looking_down(
        11328.0,
        [SIZE[0] as u32, SIZE[1] as u32],
        600.0,
        676.0,
        Distortion {
            k1: -0.15,
            k2: 0.05,
            k3: 0.0,
            p1: 2e-4,
            p2: -1e-4,
        },
    )
}

/// A rendered pair of a tilted bed with a bump, at `bits` of grey level.
fn images(bits: u8) -> (GrayImage, GrayImage) {
    let surface = |x: f64, y: f64| 0.02 * x + 0.04 * (-(x * x + y * y) / 20.0).exp();
    let mut prm = RenderParams::speckle(3, 600.0 / 11328.0);
    prm.bits = bits;
    let [l, r] = render_pair(&pair(), SIZE, &surface, &prm).unwrap();
    (l, r)
}

fn run(l: &GrayImage, r: &GrayImage, prm: &CorrelateParams, gpu: bool) -> Correlation {
    let solver = gpu.then_some(&GpuWaves as &dyn stereoct_stereo::correlate::WaveSolverFactory);
    correlate_with(&pair(), l, r, prm, None, None, solver).unwrap()
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_waves_match_the_cpu_reference_point_for_point() {
    for (bits, subset) in [(8, 29), (12, 21)] {
        let (l, r) = images(bits);
        let prm = CorrelateParams {
            subset_px: subset,
            ..CorrelateParams::default()
        };
        let cpu = run(&l, &r, &prm, false);
        let gpu = run(&l, &r, &prm, true);
        assert_eq!(cpu.points.len(), gpu.points.len());
        let n = cpu.points.len();
        assert!(
            cpu.matched as f64 > 0.8 * n as f64,
            "{} of {n}",
            cpu.matched
        );
        let (mut differ, mut d2, mut dmax, mut both) = (0usize, 0.0, 0.0f64, 0usize);
        let mut zncc_max = 0.0f64;
        let mut sigma_ratio = Vec::new();
        for (c, g) in cpu.points.iter().zip(&gpu.points) {
            assert_eq!((c.x, c.y), (g.x, g.y));
            if c.is_valid() != g.is_valid() {
                differ += 1;
                continue;
            }
            if !c.is_valid() {
                continue;
            }
            both += 1;
            let d = ((c.q - g.q).powi(2) + (c.r - g.r).powi(2)).sqrt();
            d2 += d * d;
            dmax = dmax.max(d);
            zncc_max = zncc_max.max((c.zncc - g.zncc).abs());
            sigma_ratio.push(g.sigma / c.sigma);
        }
        let rms = (d2 / both as f64).sqrt();
        sigma_ratio.sort_by(f64::total_cmp);
        let (lo, hi) = (sigma_ratio[0], sigma_ratio[sigma_ratio.len() - 1]);
        eprintln!(
            "{bits} bit, {subset} px: {both} both matched, {differ} differ, position rms {rms:.2e} \
             max {dmax:.2e} px, zncc max diff {zncc_max:.1e}, sigma ratio {lo:.3}..{hi:.3}"
        );
        assert!(
            differ * 200 <= n,
            "{differ} of {n} points matched on one side only"
        );
        assert!(rms < 2e-4 && dmax < 5e-3, "rms {rms} px, max {dmax} px");
        assert!(zncc_max < 2e-4, "zncc differs by {zncc_max}");
        assert!(lo > 0.98 && hi < 1.02, "sigma ratio {lo}..{hi}");
    }
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_waves_refuse_informed_subsets() {
    let (l, r) = images(8);
    let prm = CorrelateParams {
        informed: Some(stereoct_stereo::correlate::Informed::default()),
        ..CorrelateParams::default()
    };
    let solver: &dyn stereoct_stereo::correlate::WaveSolverFactory = &GpuWaves;
    let err = correlate_with(&pair(), &l, &r, &prm, None, None, Some(solver)).unwrap_err();
    assert!(
        err.is_usage() && err.to_string().contains("CPU only"),
        "{err}"
    );
}
