//! Correlation speed at the dissertation's set-up: one rendered pair, 55 and 29 px subsets
//! every 5 px, the cases interleaved; points per second and seconds per pair (min /
//! median / max), and what the dissertation's 142,000-point region would take.

use std::time::Instant;

use crate::Result;
use crate::camera::{Distortion, StereoPair};
use crate::correlate::{CorrelateParams, WaveSolverFactory, correlate, correlate_with};
use crate::render::{RenderParams, render_pair};

/// Points of the dissertation's analysis region (4240 x 2824 px, step 5).
const REGION_POINTS: f64 = 142_000.0;

/// The dissertation's cameras (35 mm lenses, 600 mm from the bed, 676 mm apart), no
/// distortion, for a `size` px sensor.
fn dissertation_pair([w, h]: [usize; 2]) -> StereoPair {
    StereoPair::looking_down(
        11328.0,
        [w as u32, h as u32],
        600.0,
        676.0,
        Distortion::default(),
    )
}

/// The timing table, as Markdown, for a `size` px pair and `runs` runs per case; with
/// `gpu`, each subset also with its propagation waves on that solver, interleaved.
pub fn correlate_table(
    size: [usize; 2],
    runs: usize,
    gpu: Option<&dyn WaveSolverFactory>,
) -> Result<String> {
    let [w, h] = size;
    let pair = dissertation_pair(size);
    // A gentle slope with a bump: disparities vary, as over a real bed.
    let surface = |x: f64, y: f64| 0.01 * x + 0.05 * (-(x * x + y * y) / 50.0).exp();
    let [l, r] = render_pair(&pair, [w, h], &surface, &RenderParams::speckle(1, 0.053))?;
    let backends: Vec<(&str, Option<&dyn WaveSolverFactory>)> = match gpu {
        Some(g) => vec![("CPU", None), ("GPU", Some(g))],
        None => vec![("CPU", None)],
    };
    let cases: Vec<(usize, &str, Option<&dyn WaveSolverFactory>)> = [55usize, 29]
        .into_iter()
        .flat_map(|s| backends.iter().map(move |&(name, b)| (s, name, b)))
        .collect();
    let mut secs = vec![Vec::new(); cases.len()];
    let mut points = vec![0usize; cases.len()];
    for _ in 0..runs.max(1) {
        for (i, &(s, _, solver)) in cases.iter().enumerate() {
            let prm = CorrelateParams {
                subset_px: s,
                step_px: 5,
                ..CorrelateParams::default()
            };
            let t = Instant::now();
            let c = correlate_with(&pair, &l, &r, &prm, None, None, solver)?;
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
        "| subset | waves on | points | points/s | s per pair min / median / max | s per 142,000 points |\n",
    );
    out.push_str("| --- | --- | --- | --- | --- | --- |\n");
    for (i, &(s, name, _)) in cases.iter().enumerate() {
        let v = &mut secs[i];
        v.sort_by(f64::total_cmp);
        let med = v[v.len() / 2];
        let rate = points[i] as f64 / med;
        out.push_str(&format!(
            "| {s} px | {name} | {} | {rate:.0} | {:.2} / {med:.2} / {:.2} | {:.1} |\n",
            points[i],
            v[0],
            v[v.len() - 1],
            REGION_POINTS / rate
        ));
    }
    Ok(out)
}

/// Appendix C's comb: fused tracks 100 um below the powder, 2.40, 1.20, 0.48 and 0.24 mm
/// wide (A-D), and a 10 mm wide part beside them, all 30 mm long in Y.
const TRACKS: [(f64, f64); 5] = [
    (-24.0, 2.40),
    (-16.0, 1.20),
    (-10.0, 0.48),
    (-5.0, 0.24),
    (8.0, 10.0),
];
const TRACK_DEPTH_MM: f64 = 0.100;
const TRACK_HALF_LENGTH_MM: f64 = 15.0;

/// The track whose fused surface (X, Y) is on, if any.
fn track_at(x: f64, y: f64) -> Option<usize> {
    (y.abs() <= TRACK_HALF_LENGTH_MM)
        .then(|| TRACKS.iter().position(|&(c, w)| (x - c).abs() <= w / 2.0))
        .flatten()
}

/// Distance from (X, Y) to the nearest track edge, mm.
fn edge_distance(x: f64, y: f64) -> f64 {
    TRACKS
        .iter()
        .map(|&(c, w)| {
            let dx = (x - c).abs() - w / 2.0;
            let dy = y.abs() - TRACK_HALF_LENGTH_MM;
            if dy <= 0.0 {
                dx.abs().min(if dx <= 0.0 { -dy } else { f64::INFINITY })
            } else if dx <= 0.0 {
                dy
            } else {
                dx.hypot(dy)
            }
        })
        .fold(f64::INFINITY, f64::min)
}

/// How one subset choice did on the comb, against the truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SubsetScore {
    pub name: String,
    pub matched: usize,
    /// rms Z error of matched points, um: all of them, those within 1 mm of a track edge,
    /// and those farther on powder and on fused metal.
    pub rms_um: f64,
    pub edge_rms_um: f64,
    pub powder_rms_um: f64,
    pub fused_rms_um: f64,
    /// Share of the control points on fused metal that failed.
    pub fused_failed: f64,
    /// Median depth of each track below the powder around it, um (truth 100); `None`
    /// where no point on the track matched.
    pub depth_um: [Option<f64>; 5],
    pub subset_px: [usize; 3],
    pub clipped: usize,
    pub seconds: f64,
}

/// Fixed against feature-informed subsets on appendix C's comb, rendered at the
/// dissertation's geometry (`size` px): the scores and their table.
pub fn subsets_table(size: [usize; 2]) -> Result<(String, Vec<SubsetScore>)> {
    use crate::correlate::Informed;
    use crate::render::{Material, Texture, render_pair_with, surface_point};
    let [w, h] = size;
    let pair = dissertation_pair(size);
    let mm_per_px = 600.0 / 11328.0;
    let surface = |x: f64, y: f64| {
        if track_at(x, y).is_some() {
            -TRACK_DEPTH_MM
        } else {
            0.0
        }
    };
    let powder = Material {
        texture: Texture::speckle(21, mm_per_px),
        background: 0.05,
        contrast: 0.4,
    };
    let fused = Material {
        texture: Texture {
            seed: 22,
            cell_mm: 6.0 * mm_per_px,
            sigma_mm: 2.5 * mm_per_px,
        },
        background: 0.7,
        contrast: 0.15,
    };
    let look = |x: f64, y: f64| {
        if track_at(x, y).is_some() {
            fused
        } else {
            powder
        }
    };
    let rp = RenderParams {
        noise: 0.004,
        ..RenderParams::speckle(21, mm_per_px)
    };
    let [l, r] = render_pair_with(&pair, size, &surface, &look, &rp)?;
    let fixed = |s: usize| CorrelateParams {
        subset_px: s,
        step_px: 5,
        ..CorrelateParams::default()
    };
    let cases = [
        ("fixed 29 px".to_string(), fixed(29)),
        ("fixed 55 px".to_string(), fixed(55)),
        (
            "informed 15-55 px".to_string(),
            CorrelateParams {
                informed: Some(Informed::default()),
                ..fixed(55)
            },
        ),
    ];
    let mut scores = Vec::new();
    for (name, prm) in cases {
        let t = Instant::now();
        let c = correlate(&pair, &l, &r, &prm)?;
        let seconds = t.elapsed().as_secs_f64();
        let (mut all, mut edge, mut pw, mut fu) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut on_fused, mut fused_failed) = (0usize, 0usize);
        // Per track: Z of matched points on it, and of powder points within 1 mm of it.
        let mut on = vec![Vec::new(); TRACKS.len()];
        let mut beside = vec![Vec::new(); TRACKS.len()];
        for p in &c.points {
            let Some(t) =
                surface_point(&pair.cameras[0], nalgebra::Point2::new(p.x, p.y), &surface)
            else {
                continue;
            };
            let track = track_at(t.x, t.y);
            if track.is_some() {
                on_fused += 1;
                fused_failed += usize::from(!p.is_valid());
            }
            if !p.is_valid() {
                continue;
            }
            let err = (p.world_mm[2] - t.z) * 1000.0;
            all.push(err);
            let d = edge_distance(t.x, t.y);
            match (d <= 1.0, track) {
                (true, _) => edge.push(err),
                (false, None) => pw.push(err),
                (false, Some(_)) => fu.push(err),
            }
            match track {
                Some(k) => on[k].push(p.world_mm[2]),
                None => {
                    for (k, &(cx, tw)) in TRACKS.iter().enumerate() {
                        let dx = (t.x - cx).abs() - tw / 2.0;
                        if dx > 0.0 && dx <= 1.0 && t.y.abs() <= TRACK_HALF_LENGTH_MM {
                            beside[k].push(p.world_mm[2]);
                        }
                    }
                }
            }
        }
        let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (!v.is_empty()).then(|| v[v.len() / 2])
        };
        let depth_um = std::array::from_fn(|k| {
            let (a, b) = (median(&mut beside[k].clone())?, median(&mut on[k].clone())?);
            Some((a - b) * 1000.0)
        });
        scores.push(SubsetScore {
            name,
            matched: c.matched,
            rms_um: rms(&all),
            edge_rms_um: rms(&edge),
            powder_rms_um: rms(&pw),
            fused_rms_um: rms(&fu),
            fused_failed: fused_failed as f64 / on_fused.max(1) as f64,
            depth_um,
            subset_px: c.subset_px,
            clipped: c.clipped,
            seconds,
        });
    }
    let mut out = format!(
        "fixed and informed subsets on appendix C's comb ({w} x {h} px, step 5; tracks \
         A-D 2.40, 1.20, 0.48, 0.24 mm wide and a 10 mm part, 100 um below the powder; \
         image noise {:.2} grey levels, estimated {:.2})\n\n",
        rp.noise * 255.0,
        crate::correlate::noise_sigma(&l)
    );
    out.push_str(
        "| subsets | matched | Z rms, um: all / within 1 mm of an edge / powder / fused | \
         failed on fused | depth A / B / C / D / part, um (truth 100) | subset px min / median / max | clipped | s |\n",
    );
    out.push_str("| --- | --- | --- | --- | --- | --- | --- | --- |\n");
    for s in &scores {
        let depth: Vec<String> = s
            .depth_um
            .iter()
            .map(|d| d.map_or("-".into(), |v| format!("{v:.0}")))
            .collect();
        out.push_str(&format!(
            "| {} | {} | {:.1} / {:.1} / {:.1} / {:.1} | {:.1} % | {} | {} / {} / {} | {} | {:.2} |\n",
            s.name,
            s.matched,
            s.rms_um,
            s.edge_rms_um,
            s.powder_rms_um,
            s.fused_rms_um,
            100.0 * s.fused_failed,
            depth.join(" / "),
            s.subset_px[0],
            s.subset_px[1],
            s.subset_px[2],
            s.clipped,
            s.seconds
        ));
    }
    Ok((out, scores))
}
