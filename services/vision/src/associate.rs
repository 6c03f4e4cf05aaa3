//! Global matching (the paper's Fig. 5): an association a_ij of predicted LED
//! i with candidate j is supported by other pairs (k, l) whose displacement
//! vectors match, d_jl ≈ d̂_ik. The largest self-consistent set wins; where
//! rival sets as large disagree, only the pairs they all share are kept. With
//! fewer than three, the answer is none, because a wrong set is worse than no
//! set.

use serde::{Deserialize, Serialize};
use vservo_model::LED_COUNT;

use crate::detect::Candidate;

/// LED `led` (0-based, G1 is 0) is candidate `candidate`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Association {
    pub led: usize,
    pub candidate: usize,
}

/// Tolerances of the matcher.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matcher {
    /// A candidate farther than this from a prediction cannot be that LED (px).
    pub gate_px: f64,
    /// Two pairs agree when their displacements differ by less than
    /// `tol_px + tol_rel * |d̂_ik|` (a prediction's error grows with distance
    /// through rotation and scale).
    pub tol_px: f64,
    pub tol_rel: f64,
    /// The fewest associations worth trusting.
    pub min_set: usize,
    /// LEDs of one gripper look alike: a member whose blob is this many times
    /// larger or smaller than the set's median area is a merge with something
    /// else, or a sliver of a hidden LED, and leaves the set.
    pub area_ratio: f64,
    /// A member whose blob's box is this many pixels wider or taller than
    /// the set's median box has grown into a neighbour (a distractor touching
    /// it): its centre lies between the two, a pixel or more off, too little
    /// for the area to tell.
    pub span_excess_px: u32,
}

impl Default for Matcher {
    fn default() -> Self {
        Self {
            gate_px: 60.0,
            tol_px: 1.5,
            tol_rel: 0.04,
            min_set: 3,
            area_ratio: 2.2,
            span_excess_px: 2,
        }
    }
}

type Set = [Option<usize>; LED_COUNT];

/// Two sets disagree when one LED has different candidates in them, or one
/// candidate different LEDs.
fn conflicts(a: &Set, b: &Set) -> bool {
    (0..LED_COUNT).any(|k| {
        let (x, y) = (a[k], b[k]);
        (x.is_some() && y.is_some() && x != y)
            || x.is_some_and(|l| (0..LED_COUNT).any(|o| o != k && b[o] == Some(l)))
    })
}

impl Matcher {
    fn agree(
        &self,
        p: &[[f64; 2]; LED_COUNT],
        c: &[Candidate],
        (i, j): (usize, usize),
        (k, l): (usize, usize),
    ) -> Option<f64> {
        let dp = [p[k][0] - p[i][0], p[k][1] - p[i][1]];
        let dc = [c[l].x - c[j].x, c[l].y - c[j].y];
        let miss = (dc[0] - dp[0]).hypot(dc[1] - dp[1]);
        (miss < self.tol_px + self.tol_rel * dp[0].hypot(dp[1])).then_some(miss)
    }

    /// The associations of `predicted` LEDs (None: not predicted in view) with
    /// `candidates`; empty when no trustworthy set exists.
    pub fn associate(
        &self,
        predicted: &[Option<[f64; 2]>; LED_COUNT],
        candidates: &[Candidate],
    ) -> Vec<Association> {
        let p: [[f64; 2]; LED_COUNT] =
            std::array::from_fn(|i| predicted[i].unwrap_or([f64::NAN; 2]));
        let mut best: Option<(usize, f64, Set)> = None;
        // The pairs every largest set shares: rivals as large that disagree
        // leave only what they all agree on.
        let mut consensus: Set = [None; LED_COUNT];
        let mut rival_as_large = false;
        for i in (0..LED_COUNT).filter(|&i| predicted[i].is_some()) {
            for (j, cj) in candidates.iter().enumerate() {
                if (cj.x - p[i][0]).hypot(cj.y - p[i][1]) > self.gate_px {
                    continue;
                }
                let (size, cost, set) = self.grow(&p, predicted, candidates, (i, j));
                match &best {
                    Some((bs, _, _)) if size < *bs => {}
                    Some((bs, bc, bset)) if size == *bs => {
                        if conflicts(&set, bset) {
                            rival_as_large = true;
                            for (c, s) in consensus.iter_mut().zip(&set) {
                                if c != s {
                                    *c = None;
                                }
                            }
                            if cost < *bc {
                                best = Some((size, cost, set));
                            }
                        }
                    }
                    _ => {
                        rival_as_large = false;
                        consensus = set;
                        best = Some((size, cost, set));
                    }
                }
            }
        }
        let Some((_, _, mut set)) = best else {
            return Vec::new();
        };
        if rival_as_large {
            set = consensus;
        }
        // Fixed-size buffers: associating allocates only its answer.
        let span = |c: &Candidate| c.size_px[0].max(c.size_px[1]);
        let (mut areas, mut spans) = ([u32::MAX; LED_COUNT], [u32::MAX; LED_COUNT]);
        let mut n = 0;
        for &l in set.iter().flatten() {
            (areas[n], spans[n]) = (candidates[l].area_px, span(&candidates[l]));
            n += 1;
        }
        areas[..n].sort_unstable();
        spans[..n].sort_unstable();
        if let (Some(&median), Some(&median_span)) = (areas[..n].get(n / 2), spans[..n].get(n / 2))
        {
            for slot in &mut set {
                if let Some(l) = *slot {
                    let r = candidates[l].area_px as f64 / median as f64;
                    let s = span(&candidates[l]);
                    let grown = s >= median_span.saturating_add(self.span_excess_px);
                    if r > self.area_ratio || r < 1.0 / self.area_ratio || grown {
                        *slot = None;
                    }
                }
            }
        }
        let out: Vec<Association> = set
            .iter()
            .enumerate()
            .filter_map(|(led, c)| c.map(|candidate| Association { led, candidate }))
            .collect();
        if out.len() >= self.min_set {
            out
        } else {
            Vec::new()
        }
    }

    /// The self-consistent set seeded by the association `seed`: every other
    /// LED takes the candidate that best supports it, then members that do not
    /// agree with all others are dropped, worst first.
    fn grow(
        &self,
        p: &[[f64; 2]; LED_COUNT],
        predicted: &[Option<[f64; 2]>; LED_COUNT],
        c: &[Candidate],
        seed: (usize, usize),
    ) -> (usize, f64, Set) {
        let mut set: Set = [None; LED_COUNT];
        let mut miss = [0.0f64; LED_COUNT];
        set[seed.0] = Some(seed.1);
        for k in (0..LED_COUNT).filter(|&k| k != seed.0 && predicted[k].is_some()) {
            let pick = (0..c.len())
                .filter(|&l| l != seed.1)
                .filter_map(|l| self.agree(p, c, seed, (k, l)).map(|m| (l, m)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((l, m)) = pick {
                // One candidate, one LED: the better-supported claim keeps it.
                if let Some(other) = (0..LED_COUNT).find(|&o| set[o] == Some(l)) {
                    if miss[other] <= m {
                        continue;
                    }
                    set[other] = None;
                }
                set[k] = Some(l);
                miss[k] = m;
            }
        }
        loop {
            let mut all = [0usize; LED_COUNT];
            let mut n = 0;
            for k in (0..LED_COUNT).filter(|&k| set[k].is_some()) {
                all[n] = k;
                n += 1;
            }
            let members = &all[..n];
            let disagreements = |a: usize| {
                members
                    .iter()
                    .filter(|&&b| {
                        b != a
                            && self
                                .agree(p, c, (a, set[a].unwrap()), (b, set[b].unwrap()))
                                .is_none()
                    })
                    .count()
            };
            let worst = members
                .iter()
                .map(|&a| (a, disagreements(a)))
                .max_by_key(|&(a, n)| (n, a != seed.0));
            match worst {
                Some((a, n)) if n > 0 => set[a] = None,
                _ => {
                    let cost = members.iter().map(|&k| miss[k]).sum();
                    return (members.len(), cost, set);
                }
            }
        }
    }
}
