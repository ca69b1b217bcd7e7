//! Input boxes with limits on the change of each input from one stage to the next.

use super::Constraint;
use crate::SolverError;
use std::cell::RefCell;

/// The inputs of `stages` stages, stored stage-major (`u[k * m + j]`, `m` channels per stage),
/// with `lo[j] ≤ u[k][j] ≤ hi[j]`, `|u[k][j] − u[k−1][j]| ≤ rate[j]` for k ≥ 1 and
/// `|u[0][j] − prev[j]| ≤ rate[j]`, `prev` the input applied last.
///
/// `prev` is read from the parameter by [`bind_parameter`](Constraint::bind_parameter) at
/// `p[prev_offset..prev_offset + m]` (or set with [`set_previous`](Self::set_previous)); with no
/// offset, and before it is first bound, stage 0 is only held to its box. A `prev[j]` outside
/// `[lo[j], hi[j]]` is clamped into it first: the applied input was in the box, and otherwise
/// the set could be empty.
///
/// The projection is exact: it splits into one chain problem per channel,
/// min Σ_k ½(x_k − y_k)² over the box and the rate limits, solved by dynamic programming
/// over the stages in O(stages²) (see [`project`](Constraint::project)). A channel with
/// `rate[j] ≥ hi[j] − lo[j]` (e.g. +∞) is a plain box: no change within it exceeds the rate.
///
/// ```
/// use atrgen_runtime::constraints::{Constraint, RateLimitedBox};
/// # fn main() -> Result<(), atrgen_runtime::SolverError> {
/// // two stages of one channel in [-1, 1], changing by at most 0.5 per stage, prev at p[0]
/// let mut set = RateLimitedBox::new(2, vec![-1.0], vec![1.0], vec![0.5], Some(0))?;
/// set.bind_parameter(&[0.0])?;
/// let mut u = [2.0, 2.0];
/// set.project(&mut u);
/// assert_eq!(u, [0.5, 1.0]);
/// # Ok(()) }
/// ```
#[derive(Debug)]
pub struct RateLimitedBox {
    stages: usize,
    lo: Vec<f64>,
    hi: Vec<f64>,
    rate: Vec<f64>,
    prev_offset: Option<usize>,
    /// The previous input, clamped into the box (allocated here, so binding allocates nothing).
    prev: Vec<f64>,
    /// Whether `prev` has been set.
    prev_bound: bool,
    scratch: RefCell<ChainScratch>,
}

/// One piece of the derivative g of a stage's value function:
/// g(x) = value + slope · (x − start) from `start` to the next piece's start (or the domain's end).
/// g is nondecreasing; it may jump up where one piece meets the next.
#[derive(Clone, Copy, Debug)]
struct Piece {
    start: f64,
    value: f64,
    slope: f64,
}

/// The memory of one channel's projection, allocated at construction.
#[derive(Debug)]
struct ChainScratch {
    current: Vec<Piece>,
    next: Vec<Piece>,
    /// The minimiser of each stage's value function over its domain.
    minimisers: Vec<f64>,
}

impl RateLimitedBox {
    /// The set of `stages` stages of `lo.len()` channels; `lo`, `hi` finite with `lo[j] ≤ hi[j]`,
    /// `rate[j] ≥ 0` (+∞ allowed), `prev_offset` where the previous input starts in p.
    pub fn new(
        stages: usize,
        lo: Vec<f64>,
        hi: Vec<f64>,
        rate: Vec<f64>,
        prev_offset: Option<usize>,
    ) -> Result<Self, SolverError> {
        if stages == 0 {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.stages",
                value: 0.0,
                expected: "at least one stage",
            });
        }
        if lo.is_empty() {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.lo",
                value: 0.0,
                expected: "at least one channel (value is the length of lo)",
            });
        }
        for (what, v) in [
            ("RateLimitedBox.hi (must match lo)", &hi),
            ("RateLimitedBox.rate (must match lo)", &rate),
        ] {
            crate::check_len(what, lo.len(), v.len())?;
        }
        if let Some(&l) = lo.iter().find(|l| !l.is_finite()) {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.lo",
                value: l,
                expected: "finite numbers",
            });
        }
        if let Some(&h) = hi.iter().find(|h| !h.is_finite()) {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.hi",
                value: h,
                expected: "finite numbers",
            });
        }
        if let Some((&l, _)) = lo.iter().zip(&hi).find(|(l, h)| l > h) {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.lo",
                value: l,
                expected: "lo[j] <= hi[j] for every channel j",
            });
        }
        if let Some(&r) = rate.iter().find(|r| r.is_nan() || **r < 0.0) {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.rate",
                value: r,
                expected: "numbers >= 0 (+inf allowed: no rate limit)",
            });
        }
        if stages.checked_mul(lo.len()).is_none()
            || prev_offset.is_some_and(|o| o.checked_add(lo.len()).is_none())
        {
            return Err(SolverError::InvalidSettings {
                field: "RateLimitedBox.stages",
                value: stages as f64,
                expected: "a size (stages x channels, prev_offset + channels) that fits in usize",
            });
        }
        // Stage k's derivative has at most 2k + 1 pieces: each stage splits one piece and adds one.
        let pieces = 2 * stages + 1;
        let channels = lo.len();
        let scratch = ChainScratch {
            current: Vec::with_capacity(pieces),
            next: Vec::with_capacity(pieces),
            minimisers: vec![0.0; stages],
        };
        Ok(RateLimitedBox {
            stages,
            lo,
            hi,
            rate,
            prev_offset,
            prev: vec![0.0; channels],
            prev_bound: false,
            scratch: RefCell::new(scratch),
        })
    }

    /// Sets the previous input (length: the number of channels, finite), clamped into the box.
    pub fn set_previous(&mut self, prev: &[f64]) -> Result<(), SolverError> {
        crate::check_len("RateLimitedBox previous input", self.lo.len(), prev.len())?;
        if !prev.iter().all(|v| v.is_finite()) {
            return Err(SolverError::NotFiniteComputation {
                what: "RateLimitedBox previous input",
            });
        }
        for (((s, &v), &l), &h) in self.prev.iter_mut().zip(prev).zip(&self.lo).zip(&self.hi) {
            *s = v.max(l).min(h);
        }
        self.prev_bound = true;
        Ok(())
    }

    /// The previous input in use (clamped into the box), if bound.
    pub fn previous(&self) -> Option<&[f64]> {
        self.prev_bound.then_some(&self.prev[..])
    }
}

/// Appends `piece`, replacing the last one if `piece` starts where it does (or before, by
/// rounding): a piece of zero length holds no point.
fn push_piece(pieces: &mut Vec<Piece>, piece: Piece) {
    match pieces.last_mut() {
        Some(last) if piece.start <= last.start => *last = piece,
        _ => pieces.push(piece),
    }
}

/// The minimiser on [pieces[0].start, end] of the convex function whose derivative the pieces
/// describe: the first point where g reaches 0, or `end` when g < 0 throughout.
fn minimiser(pieces: &[Piece], end: f64) -> f64 {
    for (i, p) in pieces.iter().enumerate() {
        if p.value >= 0.0 {
            return p.start;
        }
        let piece_end = pieces.get(i + 1).map_or(end, |q| q.start);
        let at_end = p.value + p.slope * (piece_end - p.start);
        if at_end >= 0.0 {
            // p.slope > 0 here (value < 0 <= at_end); the clamp absorbs rounding
            return (p.start - p.value / p.slope).max(p.start).min(piece_end);
        }
    }
    end
}

/// Projects one channel, the entries `x[j], x[j + stride], ..` of `stages` stages, onto
/// {lo ≤ x_k ≤ hi, |x_k − x_{k−1}| ≤ rate, x_{−1} = prev (if any)}, with rate < hi − lo.
///
/// V_k(x) = ½(x − y_k)² + min over |x' − x| ≤ rate of V_{k−1}(x') is the least cost of stages
/// 0..k ending at x_k = x, on its domain [a_k, b_k] = [max(lo, a_{k−1} − rate), min(hi, b_{k−1} + rate)]
/// (for k = 0: the box within rate of prev). Its derivative g_k is kept as pieces. With m the
/// minimiser of V_{k−1}, the windowed minimum's derivative is g_{k−1}(x + rate) left of
/// m − rate, 0 on [m − rate, m + rate] and g_{k−1}(x − rate) right of m + rate; g_k adds
/// x − y_k. Going back, x_{N−1} = m_{N−1} and x_{k−1} = clamp(m_{k−1}, x_k − rate, x_k + rate).
#[allow(clippy::too_many_arguments)]
fn project_channel(
    x: &mut [f64],
    j: usize,
    stride: usize,
    stages: usize,
    (lo, hi, rate): (f64, f64, f64),
    prev: Option<f64>,
    scratch: &mut ChainScratch,
) {
    let ChainScratch {
        current,
        next,
        minimisers,
    } = scratch;
    let (mut a, mut b) = match prev {
        Some(q) => ((q - rate).max(lo), (q + rate).min(hi)),
        None => (lo, hi),
    };
    current.clear();
    current.push(Piece {
        start: a,
        value: a - x[j],
        slope: 1.0,
    });
    minimisers[0] = minimiser(current, b);
    for k in 1..stages {
        let m = minimisers[k - 1];
        let (a_prev, b_prev) = (a, b);
        a = (a_prev - rate).max(lo);
        b = (b_prev + rate).min(hi);
        next.clear();
        let y = x[k * stride + j];
        // g_k adds x − y_k to each piece of the windowed minimum's derivative
        let push = |next: &mut Vec<Piece>, start: f64, value: f64, slope: f64| {
            push_piece(
                next,
                Piece {
                    start,
                    value: value + start - y,
                    slope: slope + 1.0,
                },
            )
        };
        // pieces [0, split) start before m; those before `first` end at or left of a once
        // moved left by rate, so they are skipped
        let split = current.partition_point(|p| p.start < m);
        let first = current[..split]
            .partition_point(|p| p.start - rate <= a)
            .saturating_sub(1);
        // left of m − rate: the pieces of g_{k−1} on [a_prev, m), moved left by rate, from a on
        for (i, p) in current.iter().enumerate().take(split).skip(first) {
            let piece_end = current.get(i + 1).map_or(b_prev, |q| q.start).min(m);
            if piece_end - rate <= a {
                continue;
            }
            let shifted = p.start - rate;
            if shifted >= a {
                push(next, shifted, p.value, p.slope);
            } else {
                push(next, a, p.value + p.slope * (a + rate - p.start), p.slope);
            }
        }
        // the window holds m: the windowed minimum is flat
        push(next, (m - rate).max(a), 0.0, 0.0);
        // right of m + rate: the pieces of g_{k−1} on (m, b_prev], moved right by rate, up to b
        // (from the piece that holds m, the last to start before it)
        for (i, p) in current.iter().enumerate().skip(split.saturating_sub(1)) {
            let piece_end = current.get(i + 1).map_or(b_prev, |q| q.start);
            if piece_end <= m {
                continue;
            }
            let (start, value) = if p.start >= m {
                (p.start, p.value)
            } else {
                (m, p.value + p.slope * (m - p.start))
            };
            if start + rate >= b {
                break;
            }
            push(next, start + rate, value, p.slope);
        }
        minimisers[k] = minimiser(next, b);
        std::mem::swap(current, next);
    }
    let mut later = minimisers[stages - 1];
    x[(stages - 1) * stride + j] = later.max(lo).min(hi);
    for k in (0..stages - 1).rev() {
        later = minimisers[k].max(later - rate).min(later + rate);
        x[k * stride + j] = later.max(lo).min(hi);
    }
}

/// Whether the channel's entries clamped into [lo, hi] keep every rate limit (then their clamp is
/// the projection: the set lies in the box, and the box's closest point is in it). O(stages).
fn clamped_is_feasible(
    x: &[f64],
    j: usize,
    stride: usize,
    stages: usize,
    (lo, hi, rate): (f64, f64, f64),
    prev: Option<f64>,
) -> bool {
    let mut before = prev;
    for k in 0..stages {
        let v = x[k * stride + j].max(lo).min(hi);
        if before.is_some_and(|b| (v - b).abs() > rate) {
            return false;
        }
        before = Some(v);
    }
    true
}

impl Constraint for RateLimitedBox {
    /// Exact projection, channel by channel (O(stages²) each, no allocation).
    fn project(&self, x: &mut [f64]) {
        let channels = self.lo.len();
        let stages = (x.len() / channels).min(self.stages);
        if stages == 0 {
            return;
        }
        let mut scratch = self.scratch.borrow_mut();
        for j in 0..channels {
            let (lo, hi, rate) = (self.lo[j], self.hi[j], self.rate[j]);
            if rate >= hi - lo {
                for k in 0..stages {
                    let v = &mut x[k * channels + j];
                    *v = v.max(lo).min(hi);
                }
                continue;
            }
            let prev = self.prev_bound.then(|| self.prev[j]);
            if clamped_is_feasible(x, j, channels, stages, (lo, hi, rate), prev) {
                // the closest point of the box is in the set: it is the projection
                for k in 0..stages {
                    let v = &mut x[k * channels + j];
                    *v = v.max(lo).min(hi);
                }
                continue;
            }
            project_channel(x, j, channels, stages, (lo, hi, rate), prev, &mut scratch);
        }
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn is_bounded(&self) -> bool {
        true
    }
    fn dimension(&self) -> Option<usize> {
        Some(self.stages * self.lo.len())
    }
    fn bind_parameter(&mut self, p: &[f64]) -> Result<(), SolverError> {
        match self.prev_offset {
            Some(offset) => {
                let end = offset + self.lo.len();
                if p.len() < end {
                    return Err(SolverError::DimensionMismatch {
                        what: "parameter (RateLimitedBox reads the previous input from it)",
                        expected: end,
                        got: p.len(),
                    });
                }
                self.set_previous(&p[offset..end])
            }
            None => Ok(()),
        }
    }
    fn parameter_len(&self) -> usize {
        self.prev_offset.map_or(0, |o| o + self.lo.len())
    }
}
