//! End-to-end solves against answers known in closed form.

mod common;

use atrgen_runtime::constraints::{Ball2, BallInf, NoConstraints, Rectangle, Sphere2};
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, Settings};
use common::{identity_f1, max_abs_diff, projection_cost, rosenbrock, Fns};

fn tight() -> Settings {
    Settings {
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        delta_tolerance: 1e-8,
        ..Settings::default()
    }
}

fn rect(lo: &[f64], hi: &[f64]) -> Box<Rectangle> {
    Box::new(Rectangle::new(Some(lo.to_vec()), Some(hi.to_vec())).unwrap())
}

/// Rosenbrock (p = [a, b]) over the box [-2, 2] × [-2, 2] with the upper bounds given.
fn rosenbrock_in_box(upper: [f64; 2]) -> Optimizer<Fns> {
    Optimizer::new(
        Fns::unconstrained(2, 2, rosenbrock),
        rect(&[-2.0, -2.0], &upper),
        None,
        tight(),
    )
    .unwrap()
}

#[test]
fn rosenbrock_minimum_inside_the_box_is_one_one() {
    let mut opt = rosenbrock_in_box([2.0, 2.0]);
    let mut u = [-1.2, 1.0];
    let st = opt.solve(&[1.0, 100.0], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    // Gradient ≤ 1e-9 and the Hessian's smallest eigenvalue ≈ 0.4 at (1, 1): |u − u*| ≲ 3e-9.
    assert!(max_abs_diff(&u, &[1.0, 1.0]) < 1e-7, "{u:?}");
    assert!(st.cost < 1e-14);
    assert!(st.last_problem_norm_fpr <= 1e-9);
}

#[test]
fn rosenbrock_with_an_active_bound_reaches_its_kkt_point() {
    // x ≤ 0.5 active: y = x² and (1 − x)² decreasing ⇒ (0.5, 0.25), multiplier −∂f/∂x = 1 > 0.
    let mut opt = rosenbrock_in_box([0.5, 2.0]);
    let mut u = [-1.0, 1.5];
    let st = opt.solve(&[1.0, 100.0], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(max_abs_diff(&u, &[0.5, 0.25]) < 1e-8, "{u:?}");
    assert!((st.cost - 0.25).abs() < 1e-9);
}

#[test]
fn an_initial_guess_far_outside_u_starts_from_its_projection() {
    // Evaluated as given, (±1e300)² overflows the cost; projected onto the box it is a corner.
    let mut opt = rosenbrock_in_box([0.5, 2.0]);
    let mut u = [1e300, -1e300];
    let st = opt.solve(&[1.0, 100.0], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(max_abs_diff(&u, &[0.5, 0.25]) < 1e-8, "{u:?}");
}

/// ½ uᵀQu + qᵀu over a box, with q built from a chosen KKT point: Qu* + q + ν = 0, ν_i ≥ 0 at
/// an upper bound, ≤ 0 at a lower bound, 0 inside. Strict convexity makes u* the solution.
#[test]
fn strictly_convex_qp_with_box_matches_its_kkt_point() {
    const N: usize = 5;
    const Q: [[f64; N]; N] = [
        [6.0, 1.0, 0.5, 0.0, 1.0],
        [1.0, 5.0, 1.0, 0.5, 0.0],
        [0.5, 1.0, 4.0, 1.0, 0.5],
        [0.0, 0.5, 1.0, 3.0, 1.0],
        [1.0, 0.0, 0.5, 1.0, 7.0],
    ];
    let lo = [-1.0; N];
    let hi = [1.0; N];
    let u_star = [1.0, 0.3, -1.0, -0.2, 1.0];
    let nu = [2.0, 0.0, -1.5, 0.0, 0.5];
    let mut q = [0.0; N];
    for i in 0..N {
        q[i] = -(0..N).map(|j| Q[i][j] * u_star[j]).sum::<f64>() - nu[i];
    }
    fn qp(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        let mut f = 0.0;
        for i in 0..N {
            g[i] = (0..N).map(|j| Q[i][j] * u[j]).sum::<f64>() + p[i];
            f += 0.5 * u[i] * (g[i] - p[i]) + p[i] * u[i];
        }
        f
    }
    let mut opt =
        Optimizer::new(Fns::unconstrained(N, N, qp), rect(&lo, &hi), None, tight()).unwrap();
    let mut u = [0.0; N];
    let st = opt.solve(&q, &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(max_abs_diff(&u, &u_star) < 1e-8, "{u:?}");
}

/// min ‖u‖² s.t. a·u = b (penalty): u* = b a / ‖a‖².
#[test]
fn penalty_problem_reaches_the_minimum_norm_point() {
    fn cost(u: &[f64], _: &[f64], _: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
        let a = [1.0, 2.0, -1.0];
        for i in 0..3 {
            g[i] = 2.0 * u[i] + a[i] * w2[0];
        }
        u.iter().map(|v| v * v).sum()
    }
    fn cons(u: &[f64], _: &[f64], _: &mut [f64], f2: &mut [f64]) {
        f2[0] = u[0] + 2.0 * u[1] - u[2] - 3.0;
    }
    let settings = Settings {
        max_outer_iterations: 40,
        tolerance: 1e-7,
        initial_tolerance: 1e-3,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(3, 0, 0, 1, cost, cons),
        Box::new(NoConstraints::new()),
        None,
        settings,
    )
    .unwrap();
    let mut u = [0.0; 3];
    let st = opt.solve(&[], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(st.f2_norm <= 1e-4);
    // ‖u_c − u*‖ = |F2(u_c)| / ‖a‖ for the quadratic penalty, so ≤ 1e-4/√6 plus inner error.
    let u_star = [0.5, 1.0, -0.5];
    assert!(max_abs_diff(&u, &u_star) < 1e-4, "{u:?}");
    assert!(st.num_outer_iterations > 1 && st.penalty > 1.0);
    assert_eq!(opt.multipliers().len(), 0);
}

/// min ½‖u − z‖² s.t. u ∈ Ball2(0, r) written as F1(u) = u ∈ C: u* = r z/‖z‖ and the
/// multiplier is y* = −∇f(u*) = z − u*.
#[test]
fn alm_projection_onto_a_ball_with_its_multiplier() {
    let sets = AlmSets {
        c: Box::new(Ball2::new(None, 1.0).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    let settings = Settings {
        tolerance: 1e-8,
        initial_tolerance: 1e-4,
        delta_tolerance: 1e-7,
        max_outer_iterations: 50,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(3, 3, 3, 0, projection_cost, identity_f1),
        Box::new(NoConstraints::new()),
        Some(sets),
        settings,
    )
    .unwrap();
    let z = [2.0, -1.0, 2.0]; // ‖z‖ = 3
    let mut u = [0.0; 3];
    let st = opt.solve(&z, &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    let u_star: Vec<f64> = z.iter().map(|v| v / 3.0).collect();
    let y_star: Vec<f64> = z.iter().zip(&u_star).map(|(a, b)| a - b).collect();
    assert!(max_abs_diff(&u, &u_star) < 1e-6, "{u:?}");
    assert!(
        max_abs_diff(opt.multipliers(), &y_star) < 1e-5,
        "{:?}",
        opt.multipliers()
    );
    assert!(st.delta_y_norm_over_c <= 1e-7);

    // Warm start from the solution and its multipliers: the inner problems are already
    // solved, so only the tolerance schedule (1e-4 down to 1e-8: five outer iterations) remains.
    let y0 = opt.multipliers().to_vec();
    let st2 = opt.solve(&z, &mut u, Some(&y0), Some(st.penalty)).unwrap();
    assert_eq!(st2.exit_status, ExitStatus::Converged);
    assert_eq!(st2.num_outer_iterations, 5, "{st2:?}");
    assert!(
        st2.num_inner_iterations < st.num_inner_iterations,
        "{st2:?} vs {st:?}"
    );
    assert!(max_abs_diff(&u, &u_star) < 1e-6, "{u:?}");
}

/// min (u0−2)² + (u1−2)² s.t. u0 + u1 ≤ 1 (F1 in (−∞, 1]) and u2 = u0 (F2), with a cost on u2:
/// + (u2 − 1)². Solution by KKT: u0 = u2, minimise 2(u0−2)²... solved below in closed form.
#[test]
fn alm_and_penalty_together_match_the_kkt_solution() {
    fn cost(u: &[f64], _: &[f64], w1: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
        // F1 = u0 + u1, F2 = u2 − u0.
        g[0] = 2.0 * (u[0] - 2.0) + w1[0] - w2[0];
        g[1] = 2.0 * (u[1] - 2.0) + w1[0];
        g[2] = 2.0 * (u[2] - 1.0) + w2[0];
        (u[0] - 2.0).powi(2) + (u[1] - 2.0).powi(2) + (u[2] - 1.0).powi(2)
    }
    fn cons(u: &[f64], _: &[f64], f1: &mut [f64], f2: &mut [f64]) {
        f1[0] = u[0] + u[1];
        f2[0] = u[2] - u[0];
    }
    // With u2 = u0 = a, u1 = 1 − a: minimise (a−2)² + (−1−a)² + (a−1)² ⇒ 6a − 4 = 0, a = 2/3.
    // Multiplier of u0 + u1 ≤ 1: y = −∂f/∂u1 = 2(2 − 1/3) = 10/3.
    let a = 2.0 / 3.0;
    let u_star = [a, 1.0 - a, a];
    let sets = AlmSets {
        c: Box::new(Rectangle::new(None, Some(vec![1.0])).unwrap()),
        y: Box::new(Rectangle::new(Some(vec![0.0]), Some(vec![1e6])).unwrap()),
    };
    let settings = Settings {
        tolerance: 1e-8,
        initial_tolerance: 1e-4,
        delta_tolerance: 1e-6,
        max_outer_iterations: 60,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(3, 0, 1, 1, cost, cons),
        Box::new(NoConstraints::new()),
        Some(sets),
        settings,
    )
    .unwrap();
    let mut u = [0.0; 3];
    let st = opt.solve(&[], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    // |F2| ≤ 1e-6 bounds the penalty's error on u at about that size.
    assert!(max_abs_diff(&u, &u_star) < 1e-5, "{u:?}");
    assert!(
        (opt.multipliers()[0] - 10.0 / 3.0).abs() < 1e-4,
        "{:?}",
        opt.multipliers()
    );
}

/// Nonconvex U = unit sphere: a linear cost cᵀu is minimised at −c/‖c‖, and ½‖u − z‖² at
/// z/‖z‖ (also for z inside the sphere).
#[test]
fn sphere_constrained_problems_reach_their_minimisers() {
    fn linear(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        g.copy_from_slice(p);
        u.iter().zip(p).map(|(a, b)| a * b).sum()
    }
    fn dist(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        let mut f = 0.0;
        for i in 0..u.len() {
            g[i] = u[i] - p[i];
            f += 0.5 * g[i] * g[i];
        }
        f
    }
    let c = [1.0, -2.0, 2.0];
    let mut opt = Optimizer::new(
        Fns::unconstrained(3, 3, linear),
        Box::new(Sphere2::new(None, 1.0).unwrap()),
        None,
        tight(),
    )
    .unwrap();
    let mut u = [0.3, 0.2, 0.1];
    let st = opt.solve(&c, &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(
        max_abs_diff(&u, &[-1.0 / 3.0, 2.0 / 3.0, -2.0 / 3.0]) < 1e-9,
        "{u:?}"
    );
    assert!((st.cost + 3.0).abs() < 1e-9);

    let z = [0.1, 0.2, -0.2]; // inside, ‖z‖ = 0.3
    let mut opt = Optimizer::new(
        Fns::unconstrained(3, 3, dist),
        Box::new(Sphere2::new(None, 1.0).unwrap()),
        None,
        tight(),
    )
    .unwrap();
    let mut u = [1.0, 0.0, 0.0];
    let st = opt.solve(&z, &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    let expected: Vec<f64> = z.iter().map(|v| v / 0.3).collect();
    assert!(max_abs_diff(&u, &expected) < 1e-8, "{u:?}");
}

/// With Y too small to hold the optimal multiplier, y stays in Y (the outer loop then leans on
/// the penalty, and u still approaches the projection as c grows).
#[test]
fn multipliers_are_kept_in_y() {
    let sets = AlmSets {
        c: Box::new(Ball2::new(None, 1.0).unwrap()),
        y: Box::new(BallInf::new(None, 0.25).unwrap()),
    };
    let settings = Settings {
        max_outer_iterations: 30,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(2, 2, 2, 0, projection_cost, identity_f1),
        Box::new(NoConstraints::new()),
        Some(sets),
        settings,
    )
    .unwrap();
    let mut u = [0.0; 2];
    let z = [3.0, 4.0]; // y* = z − z/5 = (2.4, 3.2), outside Y
    let st = opt.solve(&z, &mut u, Some(&[5.0, -5.0]), None).unwrap();
    assert!(
        opt.multipliers().iter().all(|y| y.abs() <= 0.25),
        "{:?}",
        opt.multipliers()
    );
    assert!(st.penalty > 100.0, "{st:?}");
    // Minimiser of ½‖u − z‖² + c/2 dist²_ball(u + y/c): close to z/5 for large c.
    assert!(max_abs_diff(&u, &[0.6, 0.8]) < 0.1, "{u:?}");
}

/// Random strictly convex QPs over random boxes, each built from a chosen KKT point with a
/// random active set (as in the fixed QP test), solved from random starts.
#[test]
fn random_box_qps_match_their_kkt_points() {
    struct Rng(u64);
    impl Rng {
        fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
        }
    }
    const N: usize = 8;
    // p = [Q row-major (N²) | q (N)].
    fn qp(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        let mut f = 0.0;
        for i in 0..N {
            let qu: f64 = (0..N).map(|j| p[i * N + j] * u[j]).sum();
            g[i] = qu + p[N * N + i];
            f += 0.5 * u[i] * qu + p[N * N + i] * u[i];
        }
        f
    }
    let mut rng = Rng(0x1234_5678_9abc_def1);
    for case in 0..20 {
        // Q = MᵀM + 0.5 I.
        let m: Vec<f64> = (0..N * N).map(|_| rng.uniform(-1.0, 1.0)).collect();
        let mut p = vec![0.0; N * N + N];
        for i in 0..N {
            for j in 0..N {
                p[i * N + j] = (0..N).map(|k| m[k * N + i] * m[k * N + j]).sum::<f64>()
                    + if i == j { 0.5 } else { 0.0 };
            }
        }
        let lo: Vec<f64> = (0..N).map(|_| rng.uniform(-2.0, -0.5)).collect();
        let hi: Vec<f64> = (0..N).map(|_| rng.uniform(0.5, 2.0)).collect();
        let mut u_star = vec![0.0; N];
        let mut nu = [0.0; N];
        for i in 0..N {
            match (rng.uniform(0.0, 3.0)) as usize {
                0 => {
                    u_star[i] = lo[i];
                    nu[i] = -rng.uniform(0.1, 2.0);
                }
                1 => {
                    u_star[i] = hi[i];
                    nu[i] = rng.uniform(0.1, 2.0);
                }
                _ => u_star[i] = rng.uniform(lo[i] + 0.1, hi[i] - 0.1),
            }
        }
        for i in 0..N {
            p[N * N + i] = -(0..N).map(|j| p[i * N + j] * u_star[j]).sum::<f64>() - nu[i];
        }
        let mut opt = Optimizer::new(
            Fns::unconstrained(N, N * N + N, qp),
            rect(&lo, &hi),
            None,
            tight(),
        )
        .unwrap();
        let mut u: Vec<f64> = (0..N).map(|_| rng.uniform(-3.0, 3.0)).collect();
        let st = opt.solve(&p, &mut u, None, None).unwrap();
        assert_eq!(st.exit_status, ExitStatus::Converged, "case {case}: {st:?}");
        // Smallest eigenvalue of Q ≥ 0.5 and AKKT ≤ 1e-9: |u − u*| ≤ 2e-9 up to rounding.
        assert!(
            max_abs_diff(&u, &u_star) < 1e-7,
            "case {case}: {u:?} vs {u_star:?}"
        );
    }
}

/// Nonconvex: min ½ uᵀAu on the unit sphere is attained at an eigenvector of the smallest
/// eigenvalue, with value λ_min/2. A = R diag(λ) Rᵀ with R a rotation in the (0,1) and (2,3)
/// planes, so the eigenvectors are known.
#[test]
fn smallest_eigenvector_on_the_sphere() {
    const N: usize = 4;
    let (c, s) = (0.6f64, 0.8f64);
    let r = [
        [c, -s, 0.0, 0.0],
        [s, c, 0.0, 0.0],
        [0.0, 0.0, c, s],
        [0.0, 0.0, -s, c],
    ];
    let lambda = [3.0, 0.5, 2.0, 5.0];
    let mut p = vec![0.0; N * N];
    for i in 0..N {
        for j in 0..N {
            p[i * N + j] = (0..N).map(|k| r[i][k] * lambda[k] * r[j][k]).sum();
        }
    }
    fn quad(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        let mut f = 0.0;
        for i in 0..N {
            g[i] = (0..N).map(|j| p[i * N + j] * u[j]).sum();
            f += 0.5 * u[i] * g[i];
        }
        f
    }
    let v_min = [r[0][1], r[1][1], r[2][1], r[3][1]];
    for start in [
        [1.0, 0.0, 0.0, 0.0],
        [0.2, -0.3, 0.9, 0.1],
        [-1.0, 1.0, 1.0, -1.0],
    ] {
        let mut opt = Optimizer::new(
            Fns::unconstrained(N, N * N, quad),
            Box::new(Sphere2::new(None, 1.0).unwrap()),
            None,
            tight(),
        )
        .unwrap();
        let mut u = start;
        let st = opt.solve(&p, &mut u, None, None).unwrap();
        assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
        assert!((st.cost - 0.25).abs() < 1e-9, "{st:?}");
        let align: f64 = u.iter().zip(&v_min).map(|(a, b)| a * b).sum();
        assert!((align.abs() - 1.0).abs() < 1e-8, "{u:?}");
    }
}

/// f(u) = −u + exp(u − 30): nearly linear at the start, so the finite-difference Lipschitz
/// estimate is tiny (≈ e⁻³⁰), the first step is ~10¹⁰ long and exp overflows. Backtracking on
/// L must recover (not report NotFiniteComputation) and reach the minimum u = 30, f = −29.
#[test]
fn overflow_on_a_long_first_step_is_recovered_by_backtracking() {
    fn cost(u: &[f64], _: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        g[0] = -1.0 + (u[0] - 30.0).exp();
        -u[0] + (u[0] - 30.0).exp()
    }
    let mut opt = Optimizer::new(
        Fns::unconstrained(1, 0, cost),
        Box::new(NoConstraints::new()),
        None,
        tight(),
    )
    .unwrap();
    let mut u = [0.0];
    let st = opt.solve(&[], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!((u[0] - 30.0).abs() < 1e-8, "{u:?}");
    assert!((st.cost + 29.0).abs() < 1e-10);
}

/// Projecting z = (0, 0.8) onto C = [2, 3] × [−0.5, 0.5] with u held in U = [−1, 1]²: C ∩ U is
/// empty, so F1 = u ∈ C cannot hold. With `exact_penalty` and Y = BallInf(ρ) the solve is that of
/// min ½‖u − z‖² + ρ dist₁(u, C) over U, in closed form for ρ = 10: u1 = 1 (as close to C as U
/// allows, multiplier −ρ), u2 = 0.5 (on C's face, multiplier z2 − 0.5 = 0.3 < ρ).
fn unreachable_box(exact_penalty: bool) -> Optimizer<Fns> {
    let sets = AlmSets {
        c: rect(&[2.0, -0.5], &[3.0, 0.5]),
        y: Box::new(BallInf::new(None, 10.0).unwrap()),
    };
    let settings = Settings {
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        delta_tolerance: 1e-8,
        penalty_update_factor: 10.0,
        max_outer_iterations: 30,
        exact_penalty,
        ..Settings::default()
    };
    Optimizer::new(
        Fns::new(2, 2, 2, 0, projection_cost, identity_f1),
        rect(&[-1.0, -1.0], &[1.0, 1.0]),
        Some(sets),
        settings,
    )
    .unwrap()
}

#[test]
fn exact_penalty_solves_an_unreachable_constraint_in_closed_form() {
    let mut opt = unreachable_box(true);
    let mut u = [0.0; 2];
    let st = opt.solve(&[0.0, 0.8], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(max_abs_diff(&u, &[1.0, 0.5]) < 1e-7, "{u:?}");
    assert!(
        max_abs_diff(opt.multipliers(), &[-10.0, 0.3]) < 1e-6,
        "{:?}",
        opt.multipliers()
    );
    // the saturated multiplier needs c·violation ≥ ρ only for its own constraint
    assert!(st.penalty < 1e6, "{st:?}");
}

#[test]
fn without_exact_penalty_an_unreachable_constraint_is_reported_not_converged() {
    let mut opt = unreachable_box(false);
    let mut u = [0.0; 2];
    let st = opt.solve(&[0.0, 0.8], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::NotConvergedIterations, "{st:?}");
    assert!(st.delta_y_norm_over_c > 0.5, "{st:?}"); // u1 stays ≥ 1 away from C
}

/// Where Y holds the optimal multiplier the exact penalty changes nothing: the ball projection
/// of `alm_projection_onto_a_ball_with_its_multiplier` with a box C instead.
#[test]
fn exact_penalty_with_a_reachable_constraint_is_the_hard_solution() {
    let sets = AlmSets {
        c: rect(&[-1.0, -1.0, -1.0], &[0.5, 0.5, 0.5]),
        y: Box::new(BallInf::new(None, 100.0).unwrap()),
    };
    let settings = Settings {
        exact_penalty: true,
        max_outer_iterations: 30,
        ..tight()
    };
    let mut opt = Optimizer::new(
        Fns::new(3, 3, 3, 0, projection_cost, identity_f1),
        Box::new(NoConstraints::new()),
        Some(sets),
        settings,
    )
    .unwrap();
    let z = [2.0, -3.0, 0.2];
    let mut u = [0.0; 3];
    let st = opt.solve(&z, &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    assert!(max_abs_diff(&u, &[0.5, -1.0, 0.2]) < 1e-7, "{u:?}");
    assert!(
        max_abs_diff(opt.multipliers(), &[1.5, -2.0, 0.0]) < 1e-6,
        "{:?}",
        opt.multipliers()
    );
}
