//! What each set declares about itself — `is_separable`, `is_convex`, `dimension` — against
//! what its projection does, so that a wrong declaration cannot hide: the ALM gives each
//! constraint its own penalty only on separable sets, accepts only a convex C, and the
//! optimizer checks each set's dimension against the problem's.

mod common;

use atrgen_runtime::constraints::{
    AffineSpace, Ball1, Ball2, BallInf, CartesianProduct, Constraint, FiniteSet, Halfspace,
    NoConstraints, Rectangle, SecondOrderCone, Simplex, Sphere2, Zero,
};
use atrgen_runtime::{Optimizer, Settings, SolverError};
use common::Fns;

/// Length used for the sets that take any length.
const N: usize = 5;

/// xorshift64: reproducible probes in [-scale, scale).
struct Probe(u64);

impl Probe {
    fn uniform(&mut self, scale: f64) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * scale
    }
    fn vec(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n).map(|_| self.uniform(scale)).collect()
    }
    fn index(&mut self, n: usize) -> usize {
        (self.0 >> 33) as usize % n
    }
}

/// A set, the length of the data it was built from (`None`: built without any, so it takes
/// every length) and the length its vectors are probed with.
struct Case {
    name: &'static str,
    set: Box<dyn Constraint>,
    data_len: Option<usize>,
}

impl Case {
    fn probe_len(&self) -> usize {
        self.data_len.unwrap_or(N)
    }
}

fn case(name: &'static str, set: impl Constraint + 'static, data_len: Option<usize>) -> Case {
    Case {
        name,
        set: Box::new(set),
        data_len,
    }
}

/// Every kind of set, with a center where one is allowed and without; two products, one of
/// which has a non-separable part. Lengths differ from N where possible, so a `dimension`
/// that ignored the data would show.
fn cases() -> Vec<Case> {
    let rect = || {
        Rectangle::new(
            Some(vec![-1.0, f64::NEG_INFINITY, 0.0]),
            Some(vec![1.0, 0.5, f64::INFINITY]),
        )
        .unwrap()
    };
    vec![
        case("Zero", Zero::new(), None),
        case("NoConstraints", NoConstraints::new(), None),
        case("Rectangle", rect(), Some(3)),
        case(
            "Rectangle, lower bounds only",
            Rectangle::new(Some(vec![0.0, -1.0, 2.0, 0.5]), None).unwrap(),
            Some(4),
        ),
        case(
            "Rectangle, upper bounds only",
            Rectangle::new(None, Some(vec![0.0, -1.0])).unwrap(),
            Some(2),
        ),
        case("BallInf", BallInf::new(None, 0.7).unwrap(), None),
        case(
            "BallInf, centered",
            BallInf::new(Some(vec![0.5, -1.0, 0.0, 2.0]), 0.7).unwrap(),
            Some(4),
        ),
        case("Ball2", Ball2::new(None, 0.8).unwrap(), None),
        case(
            "Ball2, centered",
            Ball2::new(Some(vec![0.5, 0.0, -0.5]), 0.8).unwrap(),
            Some(3),
        ),
        case("Ball1", Ball1::new(None, 1.1).unwrap(), None),
        case(
            "Ball1, centered",
            Ball1::new(Some(vec![0.0, 0.2, 0.0, -0.3]), 1.1).unwrap(),
            Some(4),
        ),
        case(
            "Halfspace",
            Halfspace::new(vec![1.0, -1.0, 2.0], -0.3).unwrap(),
            Some(3),
        ),
        case("Simplex", Simplex::new(1.5).unwrap(), None),
        case("SecondOrderCone", SecondOrderCone::new(0.7).unwrap(), None),
        case(
            "AffineSpace",
            AffineSpace::new(
                vec![1.0, 2.0, 0.0, -1.0, 0.0, 1.0, 1.0, 1.0],
                vec![0.5, -1.0],
            )
            .unwrap(),
            Some(4),
        ),
        case("Sphere2", Sphere2::new(None, 1.5).unwrap(), None),
        case(
            "Sphere2, centered",
            Sphere2::new(Some(vec![1.0, -1.0, 0.5]), 1.5).unwrap(),
            Some(3),
        ),
        case(
            "FiniteSet",
            FiniteSet::new(vec![vec![0.0; 3], vec![1.0; 3], vec![-1.0, 1.0, 0.0]]).unwrap(),
            Some(3),
        ),
        case(
            "FiniteSet, one point",
            FiniteSet::new(vec![vec![0.5, -0.5]]).unwrap(),
            Some(2),
        ),
        case(
            "CartesianProduct of boxes",
            CartesianProduct::new()
                .add(3, Box::new(rect()))
                .unwrap()
                .add(6, Box::new(BallInf::new(None, 0.3).unwrap()))
                .unwrap(),
            Some(6),
        ),
        case(
            "CartesianProduct with a ball",
            CartesianProduct::new()
                .add(3, Box::new(rect()))
                .unwrap()
                .add(5, Box::new(Ball2::new(None, 0.3).unwrap()))
                .unwrap(),
            Some(5),
        ),
        case(
            "CartesianProduct with a centered ball second",
            CartesianProduct::new()
                .add(3, Box::new(rect()))
                .unwrap()
                .add(5, Box::new(Ball2::new(Some(vec![0.5, -0.5]), 0.4).unwrap()))
                .unwrap(),
            Some(5),
        ),
        case(
            "CartesianProduct with a finite set",
            CartesianProduct::new()
                .add(2, Box::new(Zero::new()))
                .unwrap()
                .add(
                    4,
                    Box::new(FiniteSet::new(vec![vec![0.0, 0.0], vec![1.0, 1.0]]).unwrap()),
                )
                .unwrap(),
            Some(4),
        ),
    ]
}

fn projected(set: &dyn Constraint, x: &[f64]) -> Vec<f64> {
    let mut p = x.to_vec();
    set.project(&mut p);
    p
}

/// Whether changing one entry of a point ever changes another entry of its projection, over
/// 400 random points in [-3, 3]ⁿ (most of them outside the bounded sets) and random entries.
fn projection_couples_entries(set: &dyn Constraint, n: usize, probe: &mut Probe) -> bool {
    (0..400).any(|_| {
        let x = probe.vec(n, 3.0);
        let mut x_moved = x.clone();
        let j = probe.index(n);
        x_moved[j] = probe.uniform(3.0);
        let (p, p_moved) = (projected(set, &x), projected(set, &x_moved));
        (0..n).any(|i| i != j && (p[i] - p_moved[i]).abs() > 1e-12)
    })
}

/// `is_separable` promises that the projection acts on each entry alone: it must be true for
/// every product of intervals (where the probes can never find a coupling) and false for
/// every other set (where 400 probes always find one). The one-point FiniteSet is left out:
/// a single point is a product of degenerate intervals, but FiniteSet declares itself
/// non-separable whatever its points, which is safe (the ALM then shares one penalty).
#[test]
fn is_separable_exactly_when_the_projection_acts_entry_by_entry() {
    let mut probe = Probe(0x2545_f491_4f6c_dd1d);
    for c in cases()
        .into_iter()
        .filter(|c| c.name != "FiniteSet, one point")
    {
        let coupled = projection_couples_entries(c.set.as_ref(), c.probe_len(), &mut probe);
        assert_eq!(
            c.set.is_separable(),
            !coupled,
            "{}: is_separable() = {}, but the probes found the entries {}",
            c.name,
            c.set.is_separable(),
            if coupled { "coupled" } else { "independent" }
        );
    }
}

/// `is_convex` against midpoints: for a convex set the midpoint of two of its points is in
/// it, so projecting it changes nothing (to rounding, 1e-9); for each nonconvex set here
/// some midpoint of two random points of it lies outside.
#[test]
fn is_convex_exactly_when_midpoints_of_members_are_members() {
    let mut probe = Probe(0x9e37_79b9_7f4a_7c15);
    for c in cases() {
        let (set, n) = (c.set.as_ref(), c.probe_len());
        let midpoint_outside = (0..400).any(|_| {
            let a = projected(set, &probe.vec(n, 3.0));
            let b = projected(set, &probe.vec(n, 3.0));
            let m: Vec<f64> = a.iter().zip(&b).map(|(x, y)| 0.5 * (x + y)).collect();
            let pm = projected(set, &m);
            m.iter().zip(&pm).any(|(x, y)| (x - y).abs() > 1e-9)
        });
        assert_eq!(
            set.is_convex(),
            !midpoint_outside,
            "{}: is_convex() = {}",
            c.name,
            set.is_convex()
        );
    }
}

fn half_square(u: &[f64], _: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    g.copy_from_slice(u);
    0.5 * u.iter().map(|v| v * v).sum::<f64>()
}

fn optimizer_over(set: Box<dyn Constraint>, n_u: usize) -> Result<(), SolverError> {
    Optimizer::new(
        Fns::unconstrained(n_u, 0, half_square),
        set,
        None,
        Settings::default(),
    )
    .map(|_| ())
}

/// `dimension` is the length of the data a set was built from (a product: its last end
/// index), or `None` for a set built without vector data: the optimizer then accepts the set
/// as U for exactly that many decision variables, or for any number.
#[test]
fn dimension_is_the_length_of_the_sets_data_and_the_optimizer_checks_it() {
    for (i, c) in cases().into_iter().enumerate() {
        assert_eq!(c.set.dimension(), c.data_len, "{}", c.name);
        // A fresh copy of the same set for each optimizer (they take ownership).
        let set = || cases().into_iter().nth(i).unwrap().set;
        match c.data_len {
            Some(d) => {
                assert!(optimizer_over(set(), d).is_ok(), "{}", c.name);
                for wrong in [d - 1, d + 1] {
                    if wrong == 0 {
                        continue;
                    }
                    match optimizer_over(set(), wrong) {
                        Err(SolverError::DimensionMismatch {
                            what: "U",
                            expected,
                            got,
                        }) => assert_eq!((expected, got), (wrong, d), "{}", c.name),
                        other => panic!("{} with n_u = {wrong}: {other:?}", c.name),
                    }
                }
            }
            None => {
                for n_u in [1, 2, 7] {
                    assert!(optimizer_over(set(), n_u).is_ok(), "{} n_u {n_u}", c.name);
                }
            }
        }
    }
}

/// `is_bounded` against the geometry, over the same cases (one-sided boxes, products with an
/// unbounded part): the projections of points 10⁶ away in 400 directions stay within 10³ of
/// the origin exactly for the bounded sets.
#[test]
fn is_bounded_exactly_when_far_points_project_near_the_origin() {
    let mut probe = Probe(0x1234_5678_9abc_def1);
    for c in cases() {
        let n = c.probe_len();
        let farthest = (0..400)
            .map(|_| {
                let p = projected(c.set.as_ref(), &probe.vec(n, 1e6));
                p.iter().map(|v| v * v).sum::<f64>().sqrt()
            })
            .fold(0.0, f64::max);
        assert_eq!(
            c.set.is_bounded(),
            farthest < 1e3,
            "{}: is_bounded() = {}, farthest projection {farthest:e}",
            c.name,
            c.set.is_bounded()
        );
    }
}

/// The infinity-norm ball around a center is the box [c − r, c + r]: its projection clamps
/// each entry there (compared with the clamp written out, on points inside and outside).
#[test]
fn centered_ball_inf_projection_is_the_clamp_to_its_box() {
    let (center, r) = (vec![0.5, -1.0, 0.0, 2.0], 0.7);
    let set = BallInf::new(Some(center.clone()), r).unwrap();
    let mut probe = Probe(0x0bad_cafe_f00d_0001);
    for _ in 0..200 {
        let x = probe.vec(4, 3.0);
        let expected: Vec<f64> = x
            .iter()
            .zip(&center)
            .map(|(&v, &c)| {
                if v > c + r {
                    c + r
                } else if v < c - r {
                    c - r
                } else {
                    v
                }
            })
            .collect();
        let p = projected(&set, &x);
        assert!(
            p.iter().zip(&expected).all(|(a, b)| (a - b).abs() <= 1e-15),
            "{x:?}: {p:?} vs {expected:?}"
        );
    }
}

/// On a tie the finite set's projection returns the point listed first, as documented (so
/// that the result does not depend on rounding-free ties being broken arbitrarily).
#[test]
fn finite_set_ties_go_to_the_first_point() {
    let (a, b) = (vec![1.0, 0.0], vec![-1.0, 0.0]);
    // (0, 0.3) is exactly as far from both: 1 + 0.09 in floating point too.
    for (first, second) in [(&a, &b), (&b, &a)] {
        let set = FiniteSet::new(vec![first.clone(), second.clone()]).unwrap();
        assert_eq!(&projected(&set, &[0.0, 0.3]), first);
        // Off the tie the nearer point wins whatever the order.
        assert_eq!(projected(&set, &[0.2, 0.3]), a);
    }
}

/// A product's later parts are checked against their own segment, end − previous end.
#[test]
fn product_parts_after_the_first_are_checked_against_their_segment() {
    let first = || Box::new(Rectangle::new(Some(vec![0.0; 3]), None).unwrap());
    let fits = CartesianProduct::new()
        .add(3, first())
        .unwrap()
        .add(5, Box::new(Ball2::new(Some(vec![0.0; 2]), 1.0).unwrap()));
    assert!(fits.is_ok());
    let too_long = CartesianProduct::new()
        .add(3, first())
        .unwrap()
        .add(5, Box::new(Ball2::new(Some(vec![0.0; 3]), 1.0).unwrap()));
    assert!(
        matches!(
            too_long,
            Err(SolverError::DimensionMismatch {
                what: "CartesianProduct part",
                expected: 2,
                got: 3,
            })
        ),
        "{:?}",
        too_long.err()
    );
}

/// θ with Σ max(u_i − θ, 0) = r by sorting (Duchi et al., 2008): the largest k with
/// u_(k) > (u_(1) + … + u_(k) − r)/k, u sorted decreasing. An independent reference for the
/// sets' own threshold, which neither sorts nor allocates.
fn threshold_by_sorting(u: &[f64], r: f64) -> f64 {
    let mut sorted = u.to_vec();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let (mut sum, mut theta) = (0.0, f64::NAN);
    for (k, &x) in sorted.iter().enumerate() {
        sum += x;
        let t = (sum - r) / (k + 1) as f64;
        if x > t {
            theta = t;
        }
    }
    theta
}

/// Every point of a grid of tenths in [−0.7, 0.7]³, also with a 4th entry −0.7, 0 or 0.7 (many
/// entries tie with the threshold θ there, to rounding), projected onto simplices and 1-norm
/// balls of a few sizes, against the projections computed with the sorted threshold, to 1e-15.
/// Michelot's iteration used to cycle on such ties for ever: (0.1, 0.1, 0.6) onto the simplex
/// of size 0.5 (θ alternating between 0.1 ± 2e-17 as the two smaller entries left and
/// re-entered the active set), and (−0.7, −0.5, −0.1) onto the unit 1-norm ball.
#[test]
fn simplex_and_ball1_projections_on_a_grid_of_ties_match_the_sorted_threshold() {
    let tenths: Vec<f64> = (-7..=7).map(|k| k as f64 / 10.0).collect();
    let mut points: Vec<Vec<f64>> = Vec::new();
    for &a in &tenths {
        for &b in &tenths {
            for &c in &tenths {
                points.push(vec![a, b, c]);
                for &d in tenths.iter().step_by(7) {
                    points.push(vec![a, b, c, d]);
                }
            }
        }
    }
    points.push(vec![0.3, 0.3 - 0.2, 0.3, 0.3, 0.6]);
    for size in [0.5, 1.0, 1.1, 1.5] {
        let simplex = Simplex::new(size).unwrap();
        let ball = Ball1::new(None, size).unwrap();
        for x in &points {
            let theta = threshold_by_sorting(x, size);
            let expected: Vec<f64> = x.iter().map(|v| (v - theta).max(0.0)).collect();
            let p = projected(&simplex, x);
            assert!(
                p.iter().zip(&expected).all(|(a, b)| (a - b).abs() <= 1e-15),
                "simplex {size}: {x:?} -> {p:?}, expected {expected:?}"
            );

            let abs: Vec<f64> = x.iter().map(|v| v.abs()).collect();
            let expected: Vec<f64> = if abs.iter().sum::<f64>() > size {
                let theta = threshold_by_sorting(&abs, size);
                x.iter()
                    .map(|v| v.signum() * (v.abs() - theta).max(0.0))
                    .collect()
            } else {
                x.clone()
            };
            let p = projected(&ball, x);
            assert!(
                p.iter().zip(&expected).all(|(a, b)| (a - b).abs() <= 1e-15),
                "ball1 {size}: {x:?} -> {p:?}, expected {expected:?}"
            );
        }
    }
}
