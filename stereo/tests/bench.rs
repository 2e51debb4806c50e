//! Correlation speed, ignored by default (run it in release):
//! `cargo test --release -p stereoct-stereo --test bench -- --ignored --nocapture`.
//!
//! Renders one pair of `STEREOCT_BENCH_SIZE` (default 1400x1000) px at the dissertation's
//! geometry and times `correlate` at 55 and 29 px subsets every 5 px, the cases interleaved,
//! `STEREOCT_BENCH_RUNS` (default 3) runs each; prints points/s, min/median/max seconds, and
//! the seconds the dissertation's 142,000-point analysis region would take at that rate.

use std::time::Instant;

use stereoct_stereo::camera::{Distortion, StereoPair};
use stereoct_stereo::correlate::{CorrelateParams, correlate};
use stereoct_stereo::render::{RenderParams, render_pair};

#[test]
#[ignore = "timing; run in release with --ignored"]
fn bench_correlate() {
    let size: Vec<usize> = std::env::var("STEREOCT_BENCH_SIZE")
        .unwrap_or_else(|_| "1400x1000".into())
        .split('x')
        .filter_map(|s| s.parse().ok())
        .collect();
    let [w, h] = [size[0], size[1]];
    let runs: usize = std::env::var("STEREOCT_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let pair = StereoPair::looking_down(
        11328.0,
        [w as u32, h as u32],
        600.0,
        676.0,
        Distortion::default(),
    );
    let surface = |x: f64, y: f64| 0.01 * x + 0.05 * (-(x * x + y * y) / 50.0).exp();
    let t = Instant::now();
    let [l, r] =
        render_pair(&pair, [w, h], &surface, &RenderParams::speckle(1, 0.053)).expect("renders");
    eprintln!(
        "rendered {w} x {h} pair in {:.2} s, {} threads",
        t.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    let subsets = [55usize, 29];
    let mut secs = vec![Vec::new(); subsets.len()];
    let mut points = vec![0usize; subsets.len()];
    for _ in 0..runs {
        for (i, &s) in subsets.iter().enumerate() {
            let prm = CorrelateParams {
                subset_px: s,
                step_px: 5,
                ..CorrelateParams::default()
            };
            let t = Instant::now();
            let c = correlate(&pair, &l, &r, &prm).expect("correlates");
            secs[i].push(t.elapsed().as_secs_f64());
            points[i] = c.matched;
        }
    }
    println!("| subset | points | points/s | s min | s median | s max | s per 142,000 points |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    for (i, s) in subsets.iter().enumerate() {
        let v = &mut secs[i];
        v.sort_by(f64::total_cmp);
        let med = v[v.len() / 2];
        let rate = points[i] as f64 / med;
        println!(
            "| {s} px | {} | {:.0} | {:.2} | {:.2} | {:.2} | {:.1} |",
            points[i],
            rate,
            v[0],
            med,
            v[v.len() - 1],
            142_000.0 / rate
        );
    }
}
