//! The fused penalty evaluation (`penalty_cost_gradient`) against the two-call path
//! (`constraints` + `cost_gradient`) on the same penalty-only problem.

use atrgen_runtime::constraints::Rectangle;
use atrgen_runtime::{
    scale_penalty_weights, Dimensions, ExitStatus, Optimizer, ProblemFunctions, Settings,
    SolverError,
};

mod common;

use common::{rollout, rollout_adjoint, ROLLOUT_STAGES};

const N: usize = ROLLOUT_STAGES;

/// F2_k = x_{k+1}² − 0.25: each state on a circle of radius 0.5, as a penalty.
fn constraints_of(x: &[f64; N + 1], f2: &mut [f64]) {
    for (k, v) in f2.iter_mut().enumerate() {
        *v = x[k + 1] * x[k + 1] - 0.25;
    }
}

/// The two-call path: `penalty_cost_gradient` keeps its default.
#[derive(Default)]
struct TwoCalls {
    constraints_calls: usize,
    cost_calls: usize,
}

impl ProblemFunctions for TwoCalls {
    fn dimensions(&self) -> Dimensions {
        Dimensions {
            n_u: N,
            n_p: 1,
            n_f1: 0,
            n_f2: N,
        }
    }
    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        _: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError> {
        self.constraints_calls += 1;
        let mut x = [0.0; N + 1];
        rollout(u, p, &mut x);
        constraints_of(&x, f2);
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        _: &[f64],
        w2: &[f64],
        g: &mut [f64],
    ) -> Result<f64, SolverError> {
        self.cost_calls += 1;
        let mut x = [0.0; N + 1];
        let f = rollout(u, p, &mut x);
        rollout_adjoint(u, p, &x, w2, g);
        Ok(f)
    }
}

/// One rollout per evaluation: f, F2 and ∇ψ together.
#[derive(Default)]
struct Fused {
    inner: TwoCalls,
    fused_calls: usize,
}

impl ProblemFunctions for Fused {
    fn dimensions(&self) -> Dimensions {
        self.inner.dimensions()
    }
    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError> {
        self.inner.constraints(u, p, f1, f2)
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        w1: &[f64],
        w2: &[f64],
        g: &mut [f64],
    ) -> Result<f64, SolverError> {
        self.inner.cost_gradient(u, p, w1, w2, g)
    }
    fn penalty_cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        c: f64,
        w2: &mut [f64],
        g: &mut [f64],
    ) -> Result<(f64, f64), SolverError> {
        self.fused_calls += 1;
        let mut x = [0.0; N + 1];
        let f = rollout(u, p, &mut x);
        constraints_of(&x, w2);
        let f2_sq = scale_penalty_weights(c, w2);
        rollout_adjoint(u, p, &x, w2, g);
        Ok((f, f2_sq))
    }
}

fn u_set() -> Box<Rectangle> {
    Box::new(Rectangle::new(Some(vec![-2.0; N]), Some(vec![2.0; N])).unwrap())
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

#[test]
fn fused_and_two_call_paths_give_the_same_solves() {
    let settings = Settings {
        tolerance: 1e-8,
        delta_tolerance: 1e-6,
        max_outer_iterations: 30,
        ..Settings::default()
    };
    let mut two = Optimizer::new(TwoCalls::default(), u_set(), None, settings).unwrap();
    let mut fused = Optimizer::new(Fused::default(), u_set(), None, settings).unwrap();
    // Cold, then warm-started from the previous answer with a new parameter.
    let (mut u_two, mut u_fused) = ([0.3; N], [0.3; N]);
    let mut c0 = None;
    for p in [[1.0], [0.8], [-0.6]] {
        let a = two.solve(&p, &mut u_two, None, c0).unwrap();
        let b = fused.solve(&p, &mut u_fused, None, c0).unwrap();
        assert_eq!(a.exit_status, ExitStatus::Converged, "{a:?}");
        assert_eq!(b.exit_status, a.exit_status);
        assert_eq!(b.num_inner_iterations, a.num_inner_iterations);
        assert_eq!(b.num_outer_iterations, a.num_outer_iterations);
        assert!(rel(a.cost, b.cost) <= 1e-12, "{} vs {}", a.cost, b.cost);
        assert!(rel(a.f2_norm, b.f2_norm) <= 1e-12 || (a.f2_norm - b.f2_norm).abs() <= 1e-15);
        for (x, y) in u_two.iter().zip(&u_fused) {
            assert!(rel(*x, *y) <= 1e-12 || (x - y).abs() <= 1e-15, "{x} vs {y}");
        }
        // The answer is the circle point closest to p reachable by the rollout: each state
        // ends within the penalty tolerance of |x| = 0.5.
        let mut x = [0.0; N + 1];
        rollout(&u_two, &p, &mut x);
        for xk in &x[1..] {
            assert!((xk * xk - 0.25).abs() <= 1e-6 * 1.01, "x = {xk}");
        }
        c0 = Some(a.penalty);
    }
    // The fused path evaluates once per point; the two-call path twice (constraints and cost),
    // plus a constraints call per outer iteration that did not end on its last evaluation.
    let f = fused.problem();
    assert!(f.fused_calls > 0);
    assert_eq!(f.inner.cost_calls, 0);
    assert_eq!(two.problem().cost_calls, f.fused_calls);
    assert!(two.problem().constraints_calls >= two.problem().cost_calls);
    assert_eq!(
        two.problem().constraints_calls - two.problem().cost_calls,
        f.inner.constraints_calls
    );
}

/// With c unchanged between outer iterations (only the tolerance tightens), each inner solve
/// resumes the previous one; the answer is that of one inner solve run to the final tolerance.
#[test]
fn tightening_the_tolerance_at_a_fixed_penalty_resumes_and_reaches_the_same_point() {
    let staged = Settings {
        initial_tolerance: 1e-2,
        tolerance: 1e-10,
        tolerance_update_factor: 0.1,
        delta_tolerance: 1e-2,
        max_outer_iterations: 20,
        ..Settings::default()
    };
    let direct = Settings {
        initial_tolerance: 1e-10,
        ..staged
    };
    let c0 = Some(1e3);
    let p = [0.9];
    let mut a = Optimizer::new(Fused::default(), u_set(), None, staged).unwrap();
    let mut b = Optimizer::new(Fused::default(), u_set(), None, direct).unwrap();
    let (mut ua, mut ub) = ([0.1; N], [0.1; N]);
    let sa = a.solve(&p, &mut ua, None, c0).unwrap();
    let sb = b.solve(&p, &mut ub, None, c0).unwrap();
    assert_eq!(sa.exit_status, ExitStatus::Converged, "{sa:?}");
    assert_eq!(sb.exit_status, ExitStatus::Converged, "{sb:?}");
    // Nine tolerance steps at the same penalty: the resumed path was taken.
    assert_eq!(sa.num_outer_iterations, 9, "{sa:?}");
    assert_eq!(sa.penalty, 1e3);
    assert_eq!(sb.penalty, 1e3);
    for (x, y) in ua.iter().zip(&ub) {
        assert!((x - y).abs() <= 1e-8, "{x} vs {y}");
    }
    assert!(rel(sa.cost, sb.cost) <= 1e-10, "{} vs {}", sa.cost, sb.cost);
}
