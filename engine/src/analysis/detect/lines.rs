//! Streaks and gouges over the layers' line profiles, kept up to date a layer at a time.
//!
//! Every number behind a layer's line flags comes from the layers within a few of it: the
//! running windows span `gouge_max_layers` (h) either side. So a layer's results are final
//! once the layers they need are in, and are kept: the upper quartile and transient of
//! layer l once layer l + h is in, its noise and gouge candidates once l + 2h is in, which
//! lines a gouge covers once no short run of candidates through it is still open, its
//! streaks h layers after that. A new layer makes the next layers' results final and works
//! out the few layers above them provisionally, so its cost does not depend on how many
//! layers lie below. [`LineTrack::flags`] equals a pass over the whole build (the tests
//! compare the two after every layer).

use std::collections::HashMap;
use std::ops::Range;

use stereoct_ingest::Grid;
use stereoct_ingest::manifest::Axis;

use super::{DetectParams, Flag, Kind, half_width, median, peaks, refine, robust_sigma, two_sided};
use crate::analysis::stats::percentile_sorted;

/// A gouge candidate: a line of one layer well below its running upper quartile.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    layer: usize,
    across: usize,
    across_mm: f64,
    /// The run it belongs to.
    run: usize,
}

type Run = Vec<Candidate>;

/// Results above the final ones, worked out for one [`LineTrack::flags`] call. Each vector
/// starts at the layer where the corresponding final one ends.
#[derive(Default)]
struct Tail {
    raw: Vec<Vec<f32>>,
    transient: Vec<Vec<f32>>,
    sigma: Vec<f64>,
    candidates: Vec<Vec<Candidate>>,
    gouged: Vec<Vec<bool>>,
    /// Lengths of the runs the tail extended or started.
    run_len: HashMap<usize, usize>,
}

pub(super) struct LineTrack {
    grid: Grid,
    axis: Axis,
    params: DetectParams,
    /// Half the layer window (h).
    half: usize,
    /// Gap and outer reach of the two-sided neighbourhoods, and a peak's reach (entries).
    gap: usize,
    outer: usize,
    reach: usize,
    layers: Vec<u32>,
    /// Each layer's detrended profile and its noise (um).
    profiles: Vec<Vec<f32>>,
    line_sigma: Vec<f64>,
    // Final results, for the layers below each vector's length.
    /// The profile minus its running upper quartile over layers, and its two-sided part.
    raw: Vec<Vec<f32>>,
    transient: Vec<Vec<f32>>,
    /// Noise of the raw transients around the layer, and the layer's gouge candidates.
    sigma: Vec<f64>,
    candidates: Vec<Vec<Candidate>>,
    /// Runs whose last candidate is in the last layer with final candidates.
    open: Vec<Run>,
    /// Length of every run by id (an open run's grows).
    run_len: Vec<usize>,
    /// The lines each layer's gouges cover.
    gouged: Vec<Vec<bool>>,
    /// Layers whose streaks are in `flags`.
    streaked: usize,
    /// Final flags: the gouges of closed runs and the streaks of the first `streaked` layers.
    flags: Vec<Flag>,
    /// Profile entries the last [`LineTrack::push`] worked on.
    push_work: usize,
}

impl LineTrack {
    pub(super) fn new(grid: Grid, axis: Axis, params: &DetectParams) -> LineTrack {
        let sp = grid.spacing_mm;
        let gap = ((0.7 / sp).round() as usize).max(2);
        LineTrack {
            grid,
            axis,
            params: params.clone(),
            half: params.gouge_max_layers.max(2) as usize,
            gap,
            outer: gap + ((2.0 / sp).round() as usize).max(4),
            reach: ((0.72 / sp).round() as usize).max(1),
            layers: Vec::new(),
            profiles: Vec::new(),
            line_sigma: Vec::new(),
            raw: Vec::new(),
            transient: Vec::new(),
            sigma: Vec::new(),
            candidates: Vec::new(),
            open: Vec::new(),
            run_len: Vec::new(),
            gouged: Vec::new(),
            streaked: 0,
            flags: Vec::new(),
            push_work: 0,
        }
    }

    /// Adds a layer's detrended line profile and its noise, then makes final what the new
    /// layer completes.
    pub(super) fn push(&mut self, layer: u32, profile: Vec<f32>, line_sigma: f64) {
        self.layers.push(layer);
        self.profiles.push(profile);
        self.line_sigma.push(line_sigma);
        let n = self.layers.len();
        let (half, none) = (self.half, Tail::default());
        let mut work = 0;
        while self.raw.len() + half < n {
            let raw = self.raw_of(self.raw.len(), n);
            self.transient.push(two_sided(&raw, self.gap, self.outer));
            self.raw.push(raw);
            work += 2 * self.window(self.raw.len() - 1, n).len();
        }
        while self.sigma.len() + 2 * half < n {
            let l = self.sigma.len();
            let sigma = self.sigma_of(&none, l, n);
            let found = self.candidates_of(l, &self.transient[l], sigma);
            let mut next = self.run_len.len();
            let (found, closed) = chain(&mut self.open, found, &mut next);
            self.run_len.resize(next, 0);
            for c in &found {
                self.run_len[c.run] += 1;
            }
            let mut done = Vec::new();
            for run in &closed {
                self.gouge_flags(&none, run, &mut |f| done.push(f));
            }
            self.flags.extend(done);
            self.sigma.push(sigma);
            self.candidates.push(found);
            work += 2 * self.window(l, n).len();
        }
        // A short open run may yet grow into a gouge, so the lines of its layers wait.
        let min_run = self.min_run();
        let held = self
            .open
            .iter()
            .filter(|r| r.len() < min_run)
            .map(|r| r[0].layer);
        let gouged_to = held.fold(self.candidates.len(), usize::min);
        while self.gouged.len() < gouged_to {
            let m = self.gouged.len();
            let g = self.gouged_of(&self.candidates[m], &self.transient[m], &|id| {
                self.run_len[id]
            });
            self.gouged.push(g);
            work += 1;
        }
        while self.streaked + half < self.gouged.len() {
            let l = self.streaked;
            let mut out = Vec::new();
            self.streak_flags(&none, l, n, &mut out);
            self.flags.extend(out);
            self.streaked += 1;
            work += self.window(l, n).len() + 1;
        }
        self.push_work = work * self.across_len();
    }

    /// Every streak and gouge flag of the layers so far.
    pub(super) fn flags(&self) -> Vec<Flag> {
        self.flags_and_work().0
    }

    /// The flags, and the profile entries the last push and this call worked on.
    fn flags_and_work(&self) -> (Vec<Flag>, usize) {
        let n = self.layers.len();
        let mut tail = Tail::default();
        let mut work = 0;
        for l in self.raw.len()..n {
            let raw = self.raw_of(l, n);
            tail.transient.push(two_sided(&raw, self.gap, self.outer));
            tail.raw.push(raw);
            work += 2 * self.window(l, n).len();
        }
        let mut open = self.open.clone();
        let mut next = self.run_len.len();
        let mut flags = self.flags.clone();
        for l in self.sigma.len()..n {
            let sigma = self.sigma_of(&tail, l, n);
            let found = self.candidates_of(l, self.transient_at(&tail, l), sigma);
            tail.sigma.push(sigma);
            let (found, closed) = chain(&mut open, found, &mut next);
            for c in &found {
                *tail.run_len.entry(c.run).or_insert(self.len_of_run(c.run)) += 1;
            }
            tail.candidates.push(found);
            for run in &closed {
                self.gouge_flags(&tail, run, &mut |f| flags.push(f));
            }
            work += 2 * self.window(l, n).len();
        }
        for run in &open {
            self.gouge_flags(&tail, run, &mut |f| flags.push(f));
        }
        let len = |id: usize| {
            tail.run_len
                .get(&id)
                .copied()
                .unwrap_or_else(|| self.len_of_run(id))
        };
        let gouged: Vec<Vec<bool>> = (self.gouged.len()..n)
            .map(|m| {
                let cands = match m.checked_sub(self.candidates.len()) {
                    None => &self.candidates[m],
                    Some(k) => &tail.candidates[k],
                };
                self.gouged_of(cands, self.transient_at(&tail, m), &len)
            })
            .collect();
        work += gouged.len();
        tail.gouged = gouged;
        for l in self.streaked..n {
            self.streak_flags(&tail, l, n, &mut flags);
            work += self.window(l, n).len() + 1;
        }
        (flags, self.push_work + work * self.across_len())
    }

    fn across_len(&self) -> usize {
        match self.axis {
            Axis::X => self.grid.ny,
            Axis::Y => self.grid.nx,
        }
    }

    fn min_run(&self) -> usize {
        self.params.gouge_min_layers.max(1) as usize
    }

    fn len_of_run(&self, id: usize) -> usize {
        self.run_len.get(id).copied().unwrap_or(0)
    }

    /// Layers of the running window around layer `l` of `n`.
    fn window(&self, l: usize, n: usize) -> Range<usize> {
        l.saturating_sub(self.half)..(l + self.half + 1).min(n)
    }

    fn raw_at<'a>(&'a self, tail: &'a Tail, l: usize) -> &'a [f32] {
        match l.checked_sub(self.raw.len()) {
            None => &self.raw[l],
            Some(k) => &tail.raw[k],
        }
    }

    fn transient_at<'a>(&'a self, tail: &'a Tail, l: usize) -> &'a [f32] {
        match l.checked_sub(self.transient.len()) {
            None => &self.transient[l],
            Some(k) => &tail.transient[k],
        }
    }

    fn sigma_at(&self, tail: &Tail, l: usize) -> f64 {
        match l.checked_sub(self.sigma.len()) {
            None => self.sigma[l],
            Some(k) => tail.sigma[k],
        }
    }

    fn gouged_at<'a>(&'a self, tail: &'a Tail, l: usize) -> &'a [bool] {
        match l.checked_sub(self.gouged.len()) {
            None => &self.gouged[l],
            Some(k) => &tail.gouged[k],
        }
    }

    /// Layer `l`'s profile minus its running upper quartile over the layers around it (a
    /// quartile, so a gouge may fill most of a short build's window).
    fn raw_of(&self, l: usize, n: usize) -> Vec<f32> {
        let window = &self.profiles[self.window(l, n)];
        let mut v = Vec::with_capacity(window.len());
        (0..self.across_len())
            .map(|a| {
                v.clear();
                v.extend(window.iter().map(|p| p[a]).filter(|x| x.is_finite()));
                if v.is_empty() {
                    return f32::NAN;
                }
                v.sort_unstable_by(f32::total_cmp);
                self.profiles[l][a] - percentile_sorted(&v, 75.0) as f32
            })
            .collect()
    }

    /// Noise of the raw transients of the layers around layer `l`.
    fn sigma_of(&self, tail: &Tail, l: usize, n: usize) -> f64 {
        let pooled: Vec<f32> = self
            .window(l, n)
            .flat_map(|m| self.raw_at(tail, m).iter().copied())
            .collect();
        robust_sigma(&pooled, 1)
    }

    /// The lines of one layer that lie a gouge's depth below their upper quartile.
    fn candidates_of(&self, l: usize, transient: &[f32], sigma: f64) -> Vec<Candidate> {
        let p = &self.params;
        let thr = p.gouge_min_um.max(p.gouge_sigmas * sigma) as f32;
        peaks(transient, -1.0, thr, self.reach)
            .into_iter()
            .map(|a| Candidate {
                layer: l,
                across: a,
                across_mm: self.across_mm(refine(transient, a)),
                run: usize::MAX,
            })
            .collect()
    }

    /// The gouge flags of a run, if it is long enough to be one.
    fn gouge_flags(&self, tail: &Tail, run: &[Candidate], out: &mut dyn FnMut(Flag)) {
        if run.len() < self.min_run() {
            return;
        }
        for c in run {
            let t = self.transient_at(tail, c.layer);
            let sigma = self.sigma_at(tail, c.layer);
            let amp = t[c.across] as f64;
            out(self.line_flag(Kind::Gouge, c.layer, t, c.across, amp, sigma));
        }
    }

    /// The lines of one layer a gouge covers (with its candidates and run lengths), left
    /// out of the streaks' persistent level.
    fn gouged_of(
        &self,
        cands: &[Candidate],
        transient: &[f32],
        len: &dyn Fn(usize) -> usize,
    ) -> Vec<bool> {
        let n = self.across_len();
        let mut g = vec![false; n];
        for c in cands.iter().filter(|c| len(c.run) >= self.min_run()) {
            let hw = half_width(transient, c.across) + self.reach;
            for x in &mut g[c.across.saturating_sub(hw)..(c.across + hw + 1).min(n)] {
                *x = true;
            }
        }
        g
    }

    /// Streaks of layer `l`: lines off their neighbours in the running median of the layers
    /// around it (gouged lines left out), and in this layer too unless a gouge covers it.
    fn streak_flags(&self, tail: &Tail, l: usize, n: usize, out: &mut Vec<Flag>) {
        let p = &self.params;
        let window = self.window(l, n);
        let mut v = Vec::with_capacity(window.len());
        let level: Vec<f32> = (0..self.across_len())
            .map(|a| {
                v.clear();
                v.extend(
                    window
                        .clone()
                        .filter(|&m| !self.gouged_at(tail, m)[a])
                        .map(|m| self.profiles[m][a])
                        .filter(|x| x.is_finite()),
                );
                median(&mut v)
            })
            .collect();
        let persistent = two_sided(&level, self.gap, self.outer);
        let sigma = self.line_sigma[l];
        let thr = p.streak_min_um.max(p.streak_sigmas * sigma) as f32;
        let now = two_sided(&self.profiles[l], self.gap, self.outer);
        let gouged = self.gouged_at(tail, l);
        for sign in [1.0f32, -1.0] {
            for a in peaks(&persistent, sign, thr, self.reach) {
                let here = if gouged[a] {
                    persistent[a]
                } else if now[a].is_finite() && sign * now[a] >= 0.5 * thr {
                    now[a]
                } else {
                    continue;
                };
                out.push(self.line_flag(Kind::Streak, l, &persistent, a, here as f64, sigma));
            }
        }
    }

    /// The across position (mm) of fractional line index `a`.
    fn across_mm(&self, a: f64) -> f64 {
        let g = &self.grid;
        match self.axis {
            Axis::X => g.origin_mm[1] + a * g.spacing_mm,
            Axis::Y => g.origin_mm[0] + a * g.spacing_mm,
        }
    }

    /// A flag over the whole line at index `a` of `v` (layer index `l`), as wide as the peak.
    fn line_flag(&self, kind: Kind, l: usize, v: &[f32], a: usize, amp: f64, sigma: f64) -> Flag {
        let sp = self.grid.spacing_mm;
        let b = self.grid.node_bounds_mm();
        let along = match self.axis {
            Axis::X => [b[0], b[1]],
            Axis::Y => [b[2], b[3]],
        };
        let c = self.across_mm(refine(v, a));
        let hw = half_width(v, a) as f64 * sp;
        let mid = 0.5 * (along[0] + along[1]);
        let (x_mm, y_mm, bbox_mm) = match self.axis {
            Axis::X => (mid, c, [along[0], along[1], c - hw, c + hw]),
            Axis::Y => (c, mid, [c - hw, c + hw, along[0], along[1]]),
        };
        Flag {
            kind,
            layer: self.layers[l],
            x_mm,
            y_mm,
            bbox_mm,
            amplitude_um: amp,
            area_mm2: (along[1] - along[0]) * 2.0 * hw,
            score: if sigma > 0.0 { amp.abs() / sigma } else { 0.0 },
        }
    }
}

/// Chains the candidates of the layer after the open runs' last into them: each extends the
/// first open run within 1 mm of it not yet extended, or starts a run (ids from `next`).
/// Returns the candidates with their runs, and the runs no candidate extended (now closed).
fn chain(
    open: &mut Vec<Run>,
    mut found: Vec<Candidate>,
    next: &mut usize,
) -> (Vec<Candidate>, Vec<Run>) {
    let mut extended = vec![false; open.len()];
    let mut fresh = Vec::new();
    for c in &mut found {
        let near = (0..open.len()).find(|&i| {
            !extended[i]
                && open[i]
                    .last()
                    .is_some_and(|r| (r.across_mm - c.across_mm).abs() <= 1.0)
        });
        match near {
            Some(i) => {
                c.run = open[i][0].run;
                open[i].push(*c);
                extended[i] = true;
            }
            None => {
                c.run = *next;
                *next += 1;
                fresh.push(vec![*c]);
            }
        }
    }
    let mut closed = Vec::new();
    let mut kept = Vec::new();
    for (run, e) in std::mem::take(open).into_iter().zip(extended) {
        if e { kept.push(run) } else { closed.push(run) }
    }
    kept.extend(fresh);
    *open = kept;
    (found, closed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The line flags in one pass over the whole build, as written before they were kept
    /// up to date layer by layer (the noise of the transients pooled over each layer's
    /// window instead of the whole build).
    fn batch(t: &LineTrack) -> Vec<Flag> {
        let (grid, axis, params) = (t.grid, t.axis, &t.params);
        let (layers, profiles, sigmas) = (&t.layers, &t.profiles, &t.line_sigma);
        let sp = grid.spacing_mm;
        let bounds = grid.node_bounds_mm();
        let mut flags = Vec::new();
        // Lines over the whole build. What stands below a line's running upper quartile over
        // layers for a few layers is a gouge (a quartile, so a gouge may fill most of a short
        // build's window); what stands off the neighbouring lines in the running median of the
        // other layers is a streak.
        let n_across = t.across_len();
        let h = params.gouge_max_layers.max(2) as usize;
        let nl = layers.len();
        let window = |l: usize| l.saturating_sub(h)..(l + h + 1).min(nl);
        let upper: Vec<Vec<f32>> = (0..nl)
            .map(|l| {
                (0..n_across)
                    .map(|a| {
                        let mut v: Vec<f32> = profiles[window(l)]
                            .iter()
                            .map(|p| p[a])
                            .filter(|x| x.is_finite())
                            .collect();
                        if v.is_empty() {
                            return f32::NAN;
                        }
                        v.sort_unstable_by(f32::total_cmp);
                        crate::analysis::stats::percentile_sorted(&v, 75.0) as f32
                    })
                    .collect()
            })
            .collect();
        let gap = ((0.7 / sp).round() as usize).max(2);
        let outer = gap + ((2.0 / sp).round() as usize).max(4);
        let transient: Vec<Vec<f32>> = profiles
            .iter()
            .zip(&upper)
            .map(|(r, b)| r.iter().zip(b).map(|(x, y)| x - y).collect())
            .collect();
        let t_sigmas: Vec<f64> = (0..nl)
            .map(|l| {
                let pooled: Vec<f32> = transient[window(l)].iter().flatten().copied().collect();
                robust_sigma(&pooled, 1)
            })
            .collect();
        let transient: Vec<Vec<f32>> = transient.iter().map(|t| two_sided(t, gap, outer)).collect();
        let gouge_thr =
            |l: usize| params.gouge_min_um.max(params.gouge_sigmas * t_sigmas[l]) as f32;
        let reach = ((0.72 / sp).round() as usize).max(1);
        let along = match axis {
            Axis::X => [bounds[0], bounds[1]],
            Axis::Y => [bounds[2], bounds[3]],
        };
        let across_mm = |a: f64| match axis {
            Axis::X => grid.origin_mm[1] + a * sp,
            Axis::Y => grid.origin_mm[0] + a * sp,
        };
        let line_flag = |kind: Kind, layer: u32, v: &[f32], a: usize, amp: f64, sigma: f64| {
            let c = across_mm(refine(v, a));
            let hw = half_width(v, a) as f64 * sp;
            let mid = 0.5 * (along[0] + along[1]);
            let (x_mm, y_mm, bbox_mm) = match axis {
                Axis::X => (mid, c, [along[0], along[1], c - hw, c + hw]),
                Axis::Y => (c, mid, [c - hw, c + hw, along[0], along[1]]),
            };
            Flag {
                kind,
                layer,
                x_mm,
                y_mm,
                bbox_mm,
                amplitude_um: amp,
                area_mm2: (along[1] - along[0]) * 2.0 * hw,
                score: if sigma > 0.0 { amp.abs() / sigma } else { 0.0 },
            }
        };
        // Gouge candidates, then runs of consecutive layers at one place.
        let mut candidates: Vec<(usize, f64, usize)> = Vec::new(); // (layer index, across mm, across index)
        for (l, t) in transient.iter().enumerate() {
            for a in peaks(t, -1.0, gouge_thr(l), reach) {
                candidates.push((l, across_mm(refine(t, a)), a));
            }
        }
        let mut runs: Vec<Vec<(usize, f64, usize)>> = Vec::new();
        for c in candidates {
            let open = runs.iter_mut().find(|r| {
                r.last()
                    .is_some_and(|&(l, y, _)| l + 1 == c.0 && (y - c.1).abs() <= 1.0)
            });
            match open {
                Some(r) => r.push(c),
                None => runs.push(vec![c]),
            }
        }
        // Lines of each layer a gouge covers, left out of the streaks' persistent level.
        let mut gouged = vec![vec![false; n_across]; nl];
        for r in &runs {
            if r.len() < params.gouge_min_layers.max(1) as usize {
                continue;
            }
            for &(l, _, a) in r {
                let t = &transient[l];
                flags.push(line_flag(
                    Kind::Gouge,
                    layers[l],
                    t,
                    a,
                    t[a] as f64,
                    t_sigmas[l],
                ));
                let hw = half_width(t, a) + reach;
                for g in &mut gouged[l][a.saturating_sub(hw)..(a + hw + 1).min(n_across)] {
                    *g = true;
                }
            }
        }
        let persistent: Vec<Vec<f32>> = (0..nl)
            .map(|l| {
                let level: Vec<f32> = (0..n_across)
                    .map(|a| {
                        let mut v: Vec<f32> = window(l)
                            .filter(|&m| !gouged[m][a])
                            .map(|m| profiles[m][a])
                            .filter(|x| x.is_finite())
                            .collect();
                        median(&mut v)
                    })
                    .collect();
                two_sided(&level, gap, outer)
            })
            .collect();
        // Streaks: lines off their neighbours persistently, and in this layer too (unless a
        // gouge covers the line in this layer).
        for (l, b) in persistent.iter().enumerate() {
            let sigma = sigmas[l];
            let thr = params.streak_min_um.max(params.streak_sigmas * sigma) as f32;
            let now = two_sided(&profiles[l], gap, outer);
            for sign in [1.0f32, -1.0] {
                for a in peaks(b, sign, thr, reach) {
                    let here = if gouged[l][a] {
                        b[a]
                    } else if now[a].is_finite() && sign * now[a] >= 0.5 * thr {
                        now[a]
                    } else {
                        continue;
                    };
                    flags.push(line_flag(Kind::Streak, layers[l], b, a, here as f64, sigma));
                }
            }
        }

        flags
    }

    const LINES: usize = 50;

    fn track() -> LineTrack {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: 60,
            ny: LINES,
        };
        LineTrack::new(grid, Axis::X, &DetectParams::default())
    }

    /// Deterministic noise in [-1, 1) for a (layer, line) pair.
    fn noise(layer: usize, a: usize) -> f32 {
        let mut h = (layer as u64) << 32 | a as u64;
        h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        h ^= h >> 31;
        (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }

    /// Layer `l`'s profile: noise, a streak on line 12 from layer 10 on, a three-layer gouge
    /// on line 30 (layers 20-22), a one-layer dip on line 40 (layer 35, too short for a
    /// gouge) and a gouge on line 20 in the last two of `n` layers.
    fn profile(l: usize, n: usize) -> Vec<f32> {
        (0..LINES)
            .map(|a| {
                let mut z = 1.5 * noise(l, a);
                if a == 12 && l >= 10 {
                    z += 10.0;
                }
                if a == 30 && (20..=22).contains(&l) {
                    z -= 25.0;
                }
                if a == 40 && l == 35 {
                    z -= 30.0;
                }
                if a == 20 && l + 2 >= n {
                    z -= 25.0;
                }
                z
            })
            .collect()
    }

    fn sorted(mut f: Vec<Flag>) -> Vec<Flag> {
        f.sort_by(|a, b| {
            (a.kind, a.layer)
                .cmp(&(b.kind, b.layer))
                .then(a.y_mm.total_cmp(&b.y_mm))
        });
        f
    }

    fn push(t: &mut LineTrack, l: usize, n: usize) {
        let p = profile(l, n);
        let sigma = robust_sigma(&p, 1);
        t.push(l as u32 + 1, p, sigma);
    }

    /// After every layer, what the track keeps and works out above it equals one pass over
    /// the layers so far, including while a gouge is still open at the top of the build.
    #[test]
    fn the_flags_after_every_layer_equal_a_pass_over_the_build() {
        const N: usize = 48;
        let mut t = track();
        for l in 0..N {
            push(&mut t, l, N);
            assert_eq!(
                sorted(t.flags()),
                sorted(batch(&t)),
                "after layer {}",
                l + 1
            );
        }
        let flags = t.flags();
        let at = |kind: Kind, line: usize| -> Vec<u32> {
            let mut v: Vec<u32> = flags
                .iter()
                .filter(|f| f.kind == kind && (f.y_mm / 0.24 - line as f64).abs() < 0.5)
                .map(|f| f.layer)
                .collect();
            v.sort_unstable();
            v
        };
        assert_eq!(at(Kind::Gouge, 30), [21, 22, 23]);
        assert_eq!(at(Kind::Gouge, 20), [47, 48]);
        assert!(
            at(Kind::Gouge, 40).is_empty(),
            "a one-layer dip is no gouge"
        );
        let streak = at(Kind::Streak, 12);
        assert!(streak.len() >= 30 && !streak.contains(&5), "{streak:?}");
        // The final results lag the top of the build by a bounded number of layers.
        assert!(t.streaked + 4 * t.half >= N, "{} of {N} final", t.streaked);
    }

    /// A layer's work (profile entries touched by its push and the flags after it) is the
    /// same at layer 500 as at layer 60: only the last few layers are reworked.
    #[test]
    fn a_layer_costs_at_layer_500_what_it_costs_at_layer_60() {
        let mut t = track();
        let mut work = Vec::new();
        for l in 0..500 {
            push(&mut t, l, usize::MAX);
            work.push(t.flags_and_work().1);
        }
        assert!(work[59] > 0);
        assert_eq!(work[59], work[499]);
        assert!(t.streaked > 480);
    }
}

#[cfg(test)]
mod bench {
    use super::*;

    /// Push and flags of one layer (ms, min / median / max over 10 layers) at growing
    /// depths, on the sample's and the full platform's line counts.
    #[test]
    #[ignore = "benchmark: cargo test --release -p stereoct-engine --lib line_track_bench -- --ignored --nocapture"]
    fn line_track_bench() {
        println!("line detectors, ms a layer (push and flags), min / median / max of 10 layers");
        for (nx, ny) in [(425usize, 316usize), (1410, 938)] {
            let grid = Grid {
                origin_mm: [0.0, 0.0],
                spacing_mm: 0.144,
                nx,
                ny,
            };
            let mut t = LineTrack::new(grid, Axis::X, &DetectParams::default());
            let mut row = format!("{nx} x {ny}:");
            for depth in [10usize, 100, 500, 1667] {
                let mut ms = Vec::new();
                while t.layers.len() < depth {
                    let l = t.layers.len() as u32 + 1;
                    let p: Vec<f32> = (0..ny)
                        .map(|j| ((j as u32 * 7919 + l * 104_729) % 1000) as f32 / 100.0)
                        .collect();
                    let t0 = std::time::Instant::now();
                    t.push(l, p, 1.0);
                    std::hint::black_box(t.flags());
                    if t.layers.len() + 10 > depth {
                        ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    }
                }
                ms.sort_by(f64::total_cmp);
                row += &format!(
                    "  layer {depth}: {:.1} / {:.1} / {:.1}",
                    ms[0],
                    ms[ms.len() / 2],
                    ms[ms.len() - 1]
                );
            }
            println!("{row}");
        }
    }
}
