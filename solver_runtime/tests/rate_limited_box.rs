//! `RateLimitedBox`: its exact projection against independent references (Dykstra's alternating
//! projections run to convergence, closed forms of the edge cases), the variational inequality
//! on random members built without the projection, and its binding to the parameter.

mod common;

use atrgen_runtime::constraints::{CartesianProduct, Constraint, RateLimitedBox, Rectangle};
use atrgen_runtime::{ExitStatus, Optimizer, Settings, SolverError};
use common::Fns;

/// xorshift64*: reproducible randomness without a dependency.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        let unit = (x.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * unit
    }
    /// One of `values`, so that ties (equal entries, points exactly at the bounds) occur.
    fn pick(&mut self, values: &[f64]) -> f64 {
        let i = (self.uniform(0.0, values.len() as f64) as usize).min(values.len() - 1);
        values[i]
    }
}

/// One channel's data.
#[derive(Clone, Copy, Debug)]
struct Channel {
    lo: f64,
    hi: f64,
    rate: f64,
}

/// The projection of one channel `y` onto {lo ≤ x ≤ hi, |x_k − x_{k−1}| ≤ rate, x_{−1} = prev}
/// by Dykstra's algorithm over three sets whose projections are closed forms: the box (with
/// stage 0 also within rate of prev), the rate limits of the pairs (0,1), (2,3), .. and those of
/// (1,2), (3,4), .. (disjoint pairs: each a 2-D slab). Run until the iterate stops moving.
fn dykstra(y: &[f64], c: Channel, prev: Option<f64>) -> Vec<f64> {
    let n = y.len();
    let project_box = |x: &mut [f64]| {
        for (k, v) in x.iter_mut().enumerate() {
            let (mut lo, mut hi) = (c.lo, c.hi);
            if let (0, Some(q)) = (k, prev) {
                lo = lo.max(q - c.rate);
                hi = hi.min(q + c.rate);
            }
            *v = v.max(lo).min(hi);
        }
    };
    let project_pairs = |x: &mut [f64], first: usize| {
        let mut k = first;
        while k + 1 < x.len() {
            let d = x[k + 1] - x[k];
            if d.abs() > c.rate {
                let shift = 0.5 * (d.abs() - c.rate) * d.signum();
                x[k] += shift;
                x[k + 1] -= shift;
            }
            k += 2;
        }
    };
    let mut x = y.to_vec();
    let mut corrections = vec![vec![0.0; n]; 3];
    for _ in 0..2_000_000 {
        // x alone can stand still for a sweep while the corrections move: watch both
        let before = (x.clone(), corrections.clone());
        for (s, corr) in corrections.iter_mut().enumerate() {
            let mut z: Vec<f64> = x.iter().zip(corr.iter()).map(|(a, b)| a + b).collect();
            let shifted = z.clone();
            match s {
                0 => project_box(&mut z),
                1 => project_pairs(&mut z, 0),
                _ => project_pairs(&mut z, 1),
            }
            for ((ci, si), zi) in corr.iter_mut().zip(&shifted).zip(&z) {
                *ci = si - zi;
            }
            x = z;
        }
        let moved = x
            .iter()
            .chain(corrections.iter().flatten())
            .zip(before.0.iter().chain(before.1.iter().flatten()))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if moved < 1e-15 {
            break;
        }
    }
    x
}

fn single(stages: usize, c: Channel, prev: Option<usize>) -> RateLimitedBox {
    RateLimitedBox::new(stages, vec![c.lo], vec![c.hi], vec![c.rate], prev).unwrap()
}

fn cost(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(a, b)| 0.5 * (a - b) * (a - b)).sum()
}

/// Whether `x` (one channel) is in the set, to `tol` (the projection's own box is checked
/// exactly by `in_box`).
fn member(x: &[f64], c: Channel, prev: Option<f64>, tol: f64) -> bool {
    let in_box = x.iter().all(|&v| c.lo - tol <= v && v <= c.hi + tol);
    let steps = x.windows(2).all(|w| (w[1] - w[0]).abs() <= c.rate + tol);
    let first = prev.map_or(true, |q| (x[0] - q).abs() <= c.rate + tol);
    in_box && steps && first
}

fn in_box(x: &[f64], c: Channel) -> bool {
    x.iter().all(|&v| c.lo <= v && v <= c.hi)
}

/// A random member built without the projection: a walk of steps ≤ rate, clamped into the box
/// (clamping towards a point of the box only shortens a step).
fn random_member(rng: &mut Rng, n: usize, c: Channel, prev: Option<f64>) -> Vec<f64> {
    let mut last = prev.unwrap_or_else(|| rng.uniform(c.lo, c.hi));
    (0..n)
        .map(|_| {
            let step = if c.rate.is_finite() { c.rate } else { 1.0 };
            last = (last + rng.uniform(-step, step)).max(c.lo).min(c.hi);
            last
        })
        .collect()
}

#[test]
fn matches_dykstra_on_random_chains() {
    let mut rng = Rng::new(7);
    for case in 0..300 {
        let n = 1 + case % 9;
        let lo = rng.uniform(-2.0, 0.5);
        let c = Channel {
            lo,
            hi: lo + rng.uniform(0.0, 3.0),
            rate: rng.uniform(0.0, 0.6),
        };
        let with_prev = case % 3 != 0;
        let prev = rng.uniform(lo - 1.0, c.hi + 1.0);
        let y: Vec<f64> = (0..n).map(|_| rng.uniform(-4.0, 4.0)).collect();
        let mut set = single(n, c, with_prev.then_some(0));
        set.bind_parameter(&[prev]).unwrap();
        let bound = with_prev.then(|| prev.max(c.lo).min(c.hi));
        let mut x = y.clone();
        set.project(&mut x);
        let reference = dykstra(&y, c, bound);
        assert!(
            member(&x, c, bound, 1e-12),
            "case {case}: {x:?} not in the set"
        );
        assert!(in_box(&x, c), "case {case}: {x:?} not in the box");
        assert!(
            member(&reference, c, bound, 1e-9),
            "case {case}: Dykstra {c:?} {bound:?} {y:?} {reference:?} vs {x:?}"
        );
        let diff = x
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(
            diff <= 1e-8,
            "case {case} {c:?} prev {bound:?} y {y:?}: {x:?} vs Dykstra {reference:?}"
        );
        // and no member is closer: the cost is not above the reference's
        assert!(cost(&x, &y) <= cost(&reference, &y) + 1e-12, "case {case}");
    }
}

#[test]
fn matches_dykstra_where_ties_are_likely() {
    // Values on a grid of the rate: minimisers land exactly on the knots m ± rate, at the box
    // ends, and on the previous input.
    let mut rng = Rng::new(21);
    let grid = [-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 1.5];
    for case in 0..300 {
        let n = 1 + case % 7;
        let c = Channel {
            lo: -1.0,
            hi: 1.0,
            rate: rng.pick(&[0.0, 0.25, 0.5, 1.0]),
        };
        let prev = rng.pick(&grid);
        let y: Vec<f64> = (0..n).map(|_| rng.pick(&grid)).collect();
        let mut set = single(n, c, Some(0));
        set.bind_parameter(&[prev]).unwrap();
        let bound = Some(prev.max(c.lo).min(c.hi));
        let mut x = y.clone();
        set.project(&mut x);
        let reference = dykstra(&y, c, bound);
        for (a, b) in x.iter().zip(&reference) {
            assert!(
                (a - b).abs() <= 1e-8,
                "case {case} {c:?} prev {prev} y {y:?}: {x:?} vs {reference:?}"
            );
        }
    }
}

#[test]
fn variational_inequality_feasibility_and_idempotence() {
    // ⟨y − Py, z − Py⟩ ≤ 0 for every member z characterises the projection onto a convex set.
    let mut rng = Rng::new(3);
    for case in 0..200 {
        let n = 1 + case % 12;
        let channels = 1 + case % 3;
        let cs: Vec<Channel> = (0..channels)
            .map(|j| {
                let lo = rng.uniform(-2.0, 0.0);
                Channel {
                    lo,
                    hi: lo + rng.uniform(0.1, 3.0),
                    rate: if j == 2 {
                        f64::INFINITY
                    } else {
                        rng.uniform(0.0, 0.5)
                    },
                }
            })
            .collect();
        let prev: Vec<f64> = cs
            .iter()
            .map(|c| rng.uniform(c.lo - 0.5, c.hi + 0.5))
            .collect();
        let mut set = RateLimitedBox::new(
            n,
            cs.iter().map(|c| c.lo).collect(),
            cs.iter().map(|c| c.hi).collect(),
            cs.iter().map(|c| c.rate).collect(),
            Some(1),
        )
        .unwrap();
        let mut p = vec![9.0];
        p.extend(&prev);
        set.bind_parameter(&p).unwrap();
        let bound: Vec<f64> = prev
            .iter()
            .zip(&cs)
            .map(|(q, c)| q.max(c.lo).min(c.hi))
            .collect();
        assert_eq!(set.previous(), Some(&bound[..]));
        let channel =
            |x: &[f64], j: usize| -> Vec<f64> { (0..n).map(|k| x[k * channels + j]).collect() };
        let members: Vec<Vec<f64>> = (0..20)
            .map(|_| {
                let per: Vec<Vec<f64>> = cs
                    .iter()
                    .zip(&bound)
                    .map(|(c, q)| random_member(&mut rng, n, *c, Some(*q)))
                    .collect();
                (0..n * channels)
                    .map(|i| per[i % channels][i / channels])
                    .collect()
            })
            .collect();
        for z in &members {
            // a member projects onto itself
            let mut pz = z.clone();
            set.project(&mut pz);
            for (a, b) in pz.iter().zip(z) {
                assert!(
                    (a - b).abs() <= 1e-12,
                    "case {case}: member moved: {z:?} -> {pz:?}"
                );
            }
        }
        for _ in 0..20 {
            let y: Vec<f64> = (0..n * channels).map(|_| rng.uniform(-4.0, 4.0)).collect();
            let mut x = y.clone();
            set.project(&mut x);
            for (j, c) in cs.iter().enumerate() {
                let xj = channel(&x, j);
                assert!(
                    member(&xj, *c, Some(bound[j]), 1e-12) && in_box(&xj, *c),
                    "case {case}, channel {j}: {x:?}"
                );
            }
            let mut again = x.clone();
            set.project(&mut again);
            for (a, b) in again.iter().zip(&x) {
                assert!((a - b).abs() <= 1e-12, "case {case}: not idempotent");
            }
            let r: Vec<f64> = y.iter().zip(&x).map(|(a, b)| a - b).collect();
            for z in &members {
                let vi: f64 = r
                    .iter()
                    .zip(z.iter().zip(&x))
                    .map(|(ri, (zi, xi))| ri * (zi - xi))
                    .sum();
                assert!(vi <= 1e-10, "case {case}: ⟨y − Py, z − Py⟩ = {vi}");
            }
        }
    }
}

#[test]
fn zero_rate_holds_every_stage_at_one_value() {
    let c = Channel {
        lo: -1.0,
        hi: 1.0,
        rate: 0.0,
    };
    // with prev: every stage is prev (clamped into the box)
    let mut set = single(4, c, Some(0));
    set.bind_parameter(&[0.3]).unwrap();
    let mut x = [5.0, -2.0, 0.1, 0.9];
    set.project(&mut x);
    assert_eq!(x, [0.3; 4]);
    set.bind_parameter(&[7.0]).unwrap();
    let mut x = [5.0, -2.0, 0.1, 0.9];
    set.project(&mut x);
    assert_eq!(x, [1.0; 4]);
    // without prev: the constant closest to y, the mean clamped into the box
    let free = single(4, c, None);
    let mut x = [0.5, -0.1, 0.2, 0.4];
    free.project(&mut x);
    for v in x {
        assert!((v - 0.25).abs() < 1e-15, "{x:?}");
    }
    let mut x = [3.0, 2.0, 0.5, 0.5];
    free.project(&mut x);
    assert_eq!(x, [1.0; 4]);
}

#[test]
fn degenerate_box_and_single_stage() {
    // lo = hi: the set is one point
    let c = Channel {
        lo: 0.4,
        hi: 0.4,
        rate: 0.1,
    };
    let mut set = single(3, c, Some(0));
    set.bind_parameter(&[-3.0]).unwrap();
    let mut x = [1.0, -1.0, 0.0];
    set.project(&mut x);
    assert_eq!(x, [0.4; 3]);
    // N = 1: the box cut to within rate of prev
    let c = Channel {
        lo: -1.0,
        hi: 1.0,
        rate: 0.2,
    };
    let mut set = single(1, c, Some(0));
    for (prev, y, want) in [
        (0.5, 0.0, 0.3),
        (0.5, 0.6, 0.6),
        (0.5, 2.0, 0.7),
        (0.95, 2.0, 1.0),
        (-4.0, 0.0, -0.8), // prev clamped to -1 first
    ] {
        set.bind_parameter(&[prev]).unwrap();
        let mut x = [y];
        set.project(&mut x);
        assert!((x[0] - want).abs() < 1e-15, "prev {prev}, y {y}: {x:?}");
    }
}

#[test]
fn infinite_or_wide_rate_is_a_plain_box() {
    let mut rng = Rng::new(5);
    for rate in [f64::INFINITY, 2.0, 50.0] {
        let set = RateLimitedBox::new(6, vec![-1.0, 0.0], vec![1.0, 2.0], vec![rate, rate], None)
            .unwrap();
        let boxed =
            Rectangle::new(Some([-1.0, 0.0].repeat(6)), Some([1.0, 2.0].repeat(6))).unwrap();
        for _ in 0..50 {
            let y: Vec<f64> = (0..12).map(|_| rng.uniform(-5.0, 5.0)).collect();
            let (mut a, mut b) = (y.clone(), y);
            set.project(&mut a);
            boxed.project(&mut b);
            assert_eq!(a, b);
        }
    }
}

#[test]
fn channels_are_stage_major_and_independent() {
    // channel 0 limited, channel 1 not: the same as projecting each alone
    let set = RateLimitedBox::new(
        3,
        vec![-1.0, -1.0],
        vec![1.0, 1.0],
        vec![0.1, f64::INFINITY],
        None,
    )
    .unwrap();
    let mut x = [1.0, 5.0, -1.0, -5.0, 1.0, 0.5];
    set.project(&mut x);
    let c0 = Channel {
        lo: -1.0,
        hi: 1.0,
        rate: 0.1,
    };
    let mut alone = [1.0, -1.0, 1.0];
    single(3, c0, None).project(&mut alone);
    let reference = dykstra(&[1.0, -1.0, 1.0], c0, None);
    for k in 0..3 {
        assert!((alone[k] - reference[k]).abs() < 1e-9);
        assert_eq!(x[2 * k], alone[k]);
    }
    assert_eq!([x[1], x[3], x[5]], [1.0, -1.0, 0.5]);
}

#[test]
fn unbound_previous_input_leaves_stage_zero_free() {
    let c = Channel {
        lo: -1.0,
        hi: 1.0,
        rate: 0.1,
    };
    let set = single(2, c, Some(0));
    assert_eq!(set.previous(), None);
    let mut x = [0.9, 0.9];
    set.project(&mut x);
    assert!((x[0] - 0.9).abs() < 1e-15 && x[1] == 0.9, "{x:?}");
}

#[test]
fn invalid_arguments_are_rejected() {
    let bad = |r: Result<RateLimitedBox, SolverError>, field: &str| match r {
        Err(SolverError::InvalidSettings { field: f, .. }) => assert_eq!(f, field),
        other => panic!("expected InvalidSettings {{ {field} }}, got {other:?}"),
    };
    bad(
        RateLimitedBox::new(0, vec![0.0], vec![1.0], vec![0.1], None),
        "RateLimitedBox.stages",
    );
    bad(
        RateLimitedBox::new(2, vec![], vec![], vec![], None),
        "RateLimitedBox.lo",
    );
    bad(
        RateLimitedBox::new(2, vec![f64::NEG_INFINITY], vec![1.0], vec![0.1], None),
        "RateLimitedBox.lo",
    );
    bad(
        RateLimitedBox::new(2, vec![0.0], vec![f64::INFINITY], vec![0.1], None),
        "RateLimitedBox.hi",
    );
    bad(
        RateLimitedBox::new(2, vec![0.0], vec![f64::NAN], vec![0.1], None),
        "RateLimitedBox.hi",
    );
    bad(
        RateLimitedBox::new(2, vec![2.0], vec![1.0], vec![0.1], None),
        "RateLimitedBox.lo",
    );
    bad(
        RateLimitedBox::new(2, vec![0.0], vec![1.0], vec![-0.1], None),
        "RateLimitedBox.rate",
    );
    bad(
        RateLimitedBox::new(2, vec![0.0], vec![1.0], vec![f64::NAN], None),
        "RateLimitedBox.rate",
    );
    bad(
        RateLimitedBox::new(
            usize::MAX,
            vec![0.0, 0.0],
            vec![1.0, 1.0],
            vec![0.1, 0.1],
            None,
        ),
        "RateLimitedBox.stages",
    );
    bad(
        RateLimitedBox::new(2, vec![0.0], vec![1.0], vec![0.1], Some(usize::MAX)),
        "RateLimitedBox.stages",
    );
    assert!(matches!(
        RateLimitedBox::new(2, vec![0.0, 0.0], vec![1.0], vec![0.1, 0.1], None),
        Err(SolverError::DimensionMismatch {
            expected: 2,
            got: 1,
            ..
        })
    ));
    assert!(matches!(
        RateLimitedBox::new(2, vec![0.0], vec![1.0], vec![0.1, 0.1], None),
        Err(SolverError::DimensionMismatch {
            expected: 1,
            got: 2,
            ..
        })
    ));
    let mut set =
        RateLimitedBox::new(2, vec![0.0, 0.0], vec![1.0, 1.0], vec![0.1, 0.1], Some(3)).unwrap();
    assert_eq!(set.parameter_len(), 5);
    assert_eq!(set.dimension(), Some(4));
    assert!(set.is_convex() && set.is_bounded() && !set.is_separable());
    assert!(matches!(
        set.bind_parameter(&[0.0; 4]),
        Err(SolverError::DimensionMismatch {
            expected: 5,
            got: 4,
            ..
        })
    ));
    assert!(matches!(
        set.bind_parameter(&[0.0, 0.0, 0.0, f64::NAN, 0.0]),
        Err(SolverError::NotFiniteComputation { .. })
    ));
    assert!(matches!(
        set.set_previous(&[0.0]),
        Err(SolverError::DimensionMismatch {
            expected: 2,
            got: 1,
            ..
        })
    ));
    assert_eq!(set.previous(), None);
    let free = RateLimitedBox::new(2, vec![0.0], vec![1.0], vec![0.1], None).unwrap();
    assert_eq!(free.parameter_len(), 0);
}

/// f(u) = ½‖u − p[..4]‖²: its minimiser over U is the projection of p[..4].
fn distance(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    for ((gi, ui), ti) in g.iter_mut().zip(u).zip(p) {
        *gi = ui - ti;
        f += 0.5 * (ui - ti) * (ui - ti);
    }
    f
}

#[test]
fn optimizer_binds_the_previous_input_from_each_solves_parameter() {
    // two stages of two channels; prev at p[4..6]; the second channel has no rate limit
    let u_set = CartesianProduct::new()
        .add(
            4,
            Box::new(
                RateLimitedBox::new(
                    2,
                    vec![-1.0, -1.0],
                    vec![1.0, 1.0],
                    vec![0.1, f64::INFINITY],
                    Some(4),
                )
                .unwrap(),
            ),
        )
        .unwrap();
    assert_eq!(u_set.parameter_len(), 6);
    let settings = Settings {
        tolerance: 1e-10,
        initial_tolerance: 1e-10,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::unconstrained(4, 6, distance),
        Box::new(u_set),
        None,
        settings,
    )
    .unwrap();
    let reference = RateLimitedBox::new(
        2,
        vec![-1.0, -1.0],
        vec![1.0, 1.0],
        vec![0.1, f64::INFINITY],
        Some(4),
    );
    let mut reference = reference.unwrap();
    for p in [
        [0.8, 0.5, 0.9, 3.0, 0.0, 0.0],
        [0.8, 0.5, 0.9, 3.0, 0.75, -0.2],
        [-0.8, 0.5, 0.9, -3.0, 2.0, 0.0],
    ] {
        let mut u = [0.0; 4];
        let status = opt.solve(&p, &mut u, None, None).unwrap();
        assert_eq!(status.exit_status, ExitStatus::Converged);
        reference.bind_parameter(&p).unwrap();
        let mut want = [p[0], p[1], p[2], p[3]];
        reference.project(&mut want);
        for (a, b) in u.iter().zip(&want) {
            assert!((a - b).abs() < 1e-9, "p {p:?}: {u:?} vs {want:?}");
        }
        let q = p[4].clamp(-1.0, 1.0);
        assert!((u[0] - q).abs() <= 0.1 + 1e-12 && (u[2] - u[0]).abs() <= 0.1 + 1e-12);
    }
    // a U that reads beyond p is refused at construction
    let short = Optimizer::new(
        Fns::unconstrained(4, 5, distance),
        Box::new(
            RateLimitedBox::new(2, vec![-1.0; 2], vec![1.0; 2], vec![0.1; 2], Some(4)).unwrap(),
        ),
        None,
        Settings::default(),
    );
    assert!(matches!(
        short,
        Err(SolverError::DimensionMismatch {
            expected: 6,
            got: 5,
            ..
        })
    ));
}

#[test]
fn a_shorter_slice_is_projected_over_the_stages_it_holds() {
    // (a product hands a part the entries it has) the first two of three stages of two channels:
    // the same as the two-stage set; less than one stage is left alone
    let lo = vec![-1.0, -1.0];
    let hi = vec![1.0, 1.0];
    let rate = vec![0.1, 0.3];
    let three = RateLimitedBox::new(3, lo.clone(), hi.clone(), rate.clone(), None).unwrap();
    let two = RateLimitedBox::new(2, lo, hi, rate, None).unwrap();
    let y = [0.9, -0.9, -0.9, 0.9];
    let (mut a, mut b) = (y, y);
    three.project(&mut a);
    two.project(&mut b);
    assert_eq!(a, b);
    assert!((a[2] - a[0]).abs() <= 0.1 + 1e-12 && (a[3] - a[1]).abs() <= 0.3 + 1e-12);
    let mut one = [5.0];
    three.project(&mut one);
    assert_eq!(one, [5.0]);
}

#[test]
fn a_member_comes_back_bit_for_bit() {
    // A member (clamped into the box it is itself) is returned exactly, also with steps of exactly
    // the rate and at the box's ends, not recomputed with rounding. Random members of
    // non-dyadic rates, and walks on a grid of the rate whose steps are exact.
    let mut rng = Rng::new(99);
    for case in 0..300 {
        let n = 1 + case % 10;
        let c = Channel {
            lo: -1.0,
            hi: 1.0,
            rate: if case % 2 == 0 {
                0.25
            } else {
                0.1 + 0.05 * rng.uniform(0.0, 1.0)
            },
        };
        let prev = if case % 2 == 0 {
            rng.pick(&[-1.0, -0.5, 0.0, 0.25, 1.0])
        } else {
            rng.uniform(-1.0, 1.0)
        };
        let z: Vec<f64> = if case % 2 == 0 {
            let mut last = prev;
            (0..n)
                .map(|_| {
                    last = (last + rng.pick(&[-0.25, 0.0, 0.25])).clamp(c.lo, c.hi);
                    last
                })
                .collect()
        } else if case % 4 == 1 {
            random_member(&mut rng, n, c, Some(prev))
        } else {
            // steps of ±rate wherever the difference comes out exactly the rate in floating point
            let mut last = prev;
            (0..n)
                .map(|_| {
                    let next = (last + rng.pick(&[-c.rate, c.rate])).clamp(c.lo, c.hi);
                    if (next - last).abs() <= c.rate {
                        last = next;
                    }
                    last
                })
                .collect()
        };
        let mut set = single(n, c, Some(0));
        set.bind_parameter(&[prev]).unwrap();
        let mut x = z.clone();
        set.project(&mut x);
        assert_eq!(
            x, z,
            "case {case}: a member moved (prev {prev}, rate {})",
            c.rate
        );
    }
}
