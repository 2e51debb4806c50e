//! Correlation speed at the dissertation's set-up: one rendered pair, 55 and 29 px subsets
//! every 5 px, the cases interleaved; points per second and seconds per pair (min /
//! median / max), and what the dissertation's 142,000-point region would take.

use std::time::Instant;

use crate::Result;
use crate::camera::{Distortion, StereoPair};
use crate::correlate::{CorrelateParams, correlate};
use crate::render::{RenderParams, render_pair};

/// Points of the dissertation's analysis region (4240 x 2824 px, step 5).
const REGION_POINTS: f64 = 142_000.0;

/// The timing table, as Markdown, for a `size` px pair and `runs` runs per case.
pub fn correlate_table(size: [usize; 2], runs: usize) -> Result<String> {
    let [w, h] = size;
    let pair = StereoPair::looking_down(
        11328.0,
        [w as u32, h as u32],
        600.0,
        676.0,
        Distortion::default(),
    );
    // A gentle slope with a bump: disparities vary, as over a real bed.
    let surface = |x: f64, y: f64| 0.01 * x + 0.05 * (-(x * x + y * y) / 50.0).exp();
    let [l, r] = render_pair(&pair, [w, h], &surface, &RenderParams::speckle(1, 0.053))?;
    let subsets = [55usize, 29];
    let mut secs = vec![Vec::new(); subsets.len()];
    let mut points = vec![0usize; subsets.len()];
    for _ in 0..runs.max(1) {
        for (i, &s) in subsets.iter().enumerate() {
            let prm = CorrelateParams {
                subset_px: s,
                step_px: 5,
                ..CorrelateParams::default()
            };
            let t = Instant::now();
            let c = correlate(&pair, &l, &r, &prm)?;
            secs[i].push(t.elapsed().as_secs_f64());
            points[i] = c.matched;
        }
    }
    let mut out = format!(
        "correlation of one {w} x {h} px rendered pair, step 5, {} runs per case interleaved, {} threads\n\n",
        runs.max(1),
        rayon::current_num_threads()
    );
    out.push_str(
        "| subset | points | points/s | s per pair min / median / max | s per 142,000 points |\n",
    );
    out.push_str("| --- | --- | --- | --- | --- |\n");
    for (i, s) in subsets.iter().enumerate() {
        let v = &mut secs[i];
        v.sort_by(f64::total_cmp);
        let med = v[v.len() / 2];
        let rate = points[i] as f64 / med;
        out.push_str(&format!(
            "| {s} px | {} | {rate:.0} | {:.2} / {med:.2} / {:.2} | {:.1} |\n",
            points[i],
            v[0],
            v[v.len() - 1],
            REGION_POINTS / rate
        ));
    }
    Ok(out)
}
