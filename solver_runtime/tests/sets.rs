//! min ½‖u − z‖² over each convex set, as U (PANOC) and as C (ALM, F1(u) = u), must give the
//! set's projection of z; the projections are checked on their own (variational inequality)
//! in the unit tests, so this checks the optimizer against them.

mod common;

use atrgen_runtime::constraints::{
    AffineSpace, Ball1, Ball2, BallInf, CartesianProduct, Constraint, FiniteSet, Halfspace,
    NoConstraints, Rectangle, SecondOrderCone, Simplex, Sphere2, Zero,
};
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, Settings};
use common::{max_abs_diff, Fns};

const N: usize = 5;

fn sets() -> Vec<(&'static str, Box<dyn Constraint>)> {
    vec![
        ("Zero", Box::new(Zero::new())),
        (
            "Rectangle",
            Box::new(
                Rectangle::new(
                    Some(vec![-1.0, f64::NEG_INFINITY, 0.0, -0.5, -2.0]),
                    Some(vec![1.0, 0.5, f64::INFINITY, 0.5, -1.0]),
                )
                .unwrap(),
            ),
        ),
        (
            "Ball2",
            Box::new(Ball2::new(Some(vec![0.5, 0.0, -0.5, 1.0, 0.0]), 0.8).unwrap()),
        ),
        ("BallInf", Box::new(BallInf::new(None, 0.7).unwrap())),
        (
            "Ball1",
            Box::new(Ball1::new(Some(vec![0.0, 0.2, 0.0, 0.0, -0.3]), 1.1).unwrap()),
        ),
        (
            "Halfspace",
            Box::new(Halfspace::new(vec![1.0, -1.0, 2.0, 0.0, 0.5], -0.3).unwrap()),
        ),
        ("Simplex", Box::new(Simplex::new(1.5).unwrap())),
        (
            "SecondOrderCone",
            Box::new(SecondOrderCone::new(0.7).unwrap()),
        ),
        (
            "AffineSpace",
            Box::new(
                AffineSpace::new(
                    vec![1.0, 2.0, 0.0, -1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0],
                    vec![0.5, -1.0],
                )
                .unwrap(),
            ),
        ),
        (
            "CartesianProduct",
            Box::new(
                CartesianProduct::new()
                    .add(2, Box::new(Ball2::new(None, 0.5).unwrap()))
                    .unwrap()
                    .add(5, Box::new(Simplex::new(1.0).unwrap()))
                    .unwrap(),
            ),
        ),
    ]
}

fn dist(u: &[f64], p: &[f64], w1: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    for i in 0..N {
        g[i] = u[i] - p[i] + w1.get(i).copied().unwrap_or(0.0);
        f += 0.5 * (u[i] - p[i]).powi(2);
    }
    f
}

fn identity(u: &[f64], _: &[f64], f1: &mut [f64], _: &mut [f64]) {
    f1.copy_from_slice(u);
}

fn points() -> Vec<[f64; N]> {
    vec![
        [2.0, -1.0, 0.5, 3.0, -0.5],
        [-0.3, 0.2, -1.7, 0.1, 0.9],
        [0.05, 0.1, 0.0, -0.2, 0.3],
    ]
}

fn tight() -> Settings {
    Settings {
        tolerance: 1e-10,
        initial_tolerance: 1e-10,
        ..Settings::default()
    }
}

#[test]
fn optimizer_over_u_returns_the_projection() {
    for (name, set) in sets() {
        for z in points() {
            let mut expected = z;
            set.project(&mut expected);
            let mut opt = Optimizer::new(
                Fns::unconstrained(N, N, dist),
                sets_by_name(name),
                None,
                tight(),
            )
            .unwrap();
            let mut u = [0.3; N];
            let st = opt.solve(&z, &mut u, None, None).unwrap();
            assert_eq!(st.exit_status, ExitStatus::Converged, "{name}: {st:?}");
            assert!(
                max_abs_diff(&u, &expected) < 1e-9,
                "{name}: {u:?} vs {expected:?}"
            );
        }
    }
}

#[test]
fn optimizer_with_the_set_as_c_returns_the_projection_and_its_multiplier() {
    for (name, set) in sets() {
        for z in points() {
            let mut expected = z;
            set.project(&mut expected);
            let alm = AlmSets {
                c: sets_by_name(name),
                y: Box::new(BallInf::new(None, 1e6).unwrap()),
            };
            let s = Settings {
                // Ball2 as C takes ~8000 inner iterations: in a debug build on a loaded machine
                // that passed the default 5 s budget (NotConvergedOutOfTime). No budget here.
                max_duration: std::time::Duration::from_secs(3600),
                tolerance: 1e-9,
                initial_tolerance: 1e-5,
                delta_tolerance: 1e-8,
                max_outer_iterations: 60,
                ..Settings::default()
            };
            let mut opt = Optimizer::new(
                Fns::new(N, N, N, 0, dist, identity),
                Box::new(NoConstraints::new()),
                Some(alm),
                s,
            )
            .unwrap();
            let mut u = [0.3; N];
            let st = opt.solve(&z, &mut u, None, None).unwrap();
            assert_eq!(st.exit_status, ExitStatus::Converged, "{name}: {st:?}");
            assert!(
                max_abs_diff(&u, &expected) < 1e-6,
                "{name}: {u:?} vs {expected:?}"
            );
            // Stationarity u − z + y = 0: the multiplier is z − Π(z).
            let y_star: Vec<f64> = z.iter().zip(&expected).map(|(a, b)| a - b).collect();
            assert!(
                max_abs_diff(opt.multipliers(), &y_star) < 1e-5,
                "{name}: y = {:?}",
                opt.multipliers()
            );
        }
    }
}

/// Nonconvex U: the sphere's minimiser is the radial projection; over a finite set PANOC
/// returns one of its points and never errs.
#[test]
fn nonconvex_sets_as_u() {
    for z in points() {
        let sphere = Sphere2::new(None, 1.5).unwrap();
        let mut expected = z;
        sphere.project(&mut expected);
        let mut opt = Optimizer::new(
            Fns::unconstrained(N, N, dist),
            Box::new(sphere),
            None,
            tight(),
        )
        .unwrap();
        let mut u = [0.3; N];
        let st = opt.solve(&z, &mut u, None, None).unwrap();
        assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
        assert!(max_abs_diff(&u, &expected) < 1e-9, "{u:?} vs {expected:?}");

        let pts = vec![vec![0.0; N], vec![1.0; N], vec![-1.0, 1.0, -1.0, 1.0, -1.0]];
        let finite = FiniteSet::new(pts.clone()).unwrap();
        let mut opt = Optimizer::new(
            Fns::unconstrained(N, N, dist),
            Box::new(finite),
            None,
            tight(),
        )
        .unwrap();
        let mut u = z;
        let st = opt.solve(&z, &mut u, None, None).unwrap();
        assert!(pts.iter().any(|p| p.as_slice() == u.as_slice()), "{u:?}");
        assert!(st.cost.is_finite());
    }
}

fn sets_by_name(name: &str) -> Box<dyn Constraint> {
    sets()
        .into_iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| s)
        .unwrap()
}

/// `is_bounded` against the geometry: the projections of far-away points stay near the
/// origin exactly for the bounded sets (the ALM relies on it to accept a multiplier set Y).
#[test]
fn is_bounded_matches_the_projection_of_far_points() {
    let mut all = sets();
    all.push(("NoConstraints", Box::new(NoConstraints)));
    all.push(("Sphere2", Box::new(Sphere2::new(None, 2.0).unwrap())));
    all.push((
        "FiniteSet",
        Box::new(FiniteSet::new(vec![vec![0.0; N], vec![1.0; N]]).unwrap()),
    ));
    all.push((
        "bounded Rectangle",
        Box::new(Rectangle::new(Some(vec![-1.0; N]), Some(vec![1.0; N])).unwrap()),
    ));
    let mut seed = 0x9e37_79b9_7f4a_7c15_u64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let directions: Vec<[f64; N]> = (0..400).map(|_| std::array::from_fn(|_| next())).collect();
    for (name, set) in &all {
        let farthest = directions
            .iter()
            .map(|d| {
                let mut x = d.map(|v| v * 1e6);
                set.project(&mut x);
                x.iter().map(|v| v * v).sum::<f64>().sqrt()
            })
            .fold(0.0, f64::max);
        assert_eq!(
            set.is_bounded(),
            farthest < 1e3,
            "{name}: is_bounded() = {}, farthest projection {farthest:e}",
            set.is_bounded()
        );
    }
}
