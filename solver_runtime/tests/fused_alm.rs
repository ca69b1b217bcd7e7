//! The fused ALM evaluation (`augmented_cost_gradient`) against the two-call path
//! (`constraints` + `cost_gradient`) on the same problem with F1 in a box: same iterations,
//! same answers, with and without the exact penalty, cold and warm-started; and the same with
//! ψ's value alone (`cost_constraints`) where the gradient is not needed.

use atrgen_runtime::constraints::{BallInf, Rectangle};
use atrgen_runtime::{
    AlmSets, AugmentedWeights, Dimensions, ExitStatus, Optimizer, ProblemFunctions, Settings,
    SolverError,
};

mod common;

use common::{rollout, rollout_adjoint, ROLLOUT_STAGES};

const N: usize = ROLLOUT_STAGES;
/// C = [LO, HI]^N: each state's square in a band around 0.25 (a ring of radius ≈ 0.5).
const LO: f64 = 0.24;
const HI: f64 = 0.26;
/// Y = BallInf(BOUND): the multipliers' bound (the exact penalty's weight with `exact_penalty`).
const BOUND: f64 = 50.0;

/// The two-call path: `augmented_cost_gradient` keeps its default (not provided).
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
            n_f1: N,
            n_f2: 0,
        }
    }
    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        _: &mut [f64],
    ) -> Result<(), SolverError> {
        self.constraints_calls += 1;
        let mut x = [0.0; N + 1];
        rollout(u, p, &mut x);
        for (v, xk) in f1.iter_mut().zip(&x[1..]) {
            *v = xk * xk;
        }
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        w1: &[f64],
        _: &[f64],
        g: &mut [f64],
    ) -> Result<f64, SolverError> {
        self.cost_calls += 1;
        let mut x = [0.0; N + 1];
        let f = rollout(u, p, &mut x);
        rollout_adjoint(u, p, &x, w1, g);
        Ok(f)
    }
}

/// One rollout per evaluation, the weights computed from F1 as the trait documents; with
/// `value_alone`, ψ's value alone too (`cost_constraints`: one rollout, no adjoint).
#[derive(Default)]
struct Fused {
    inner: TwoCalls,
    fused_calls: usize,
    value_alone: bool,
    value_calls: usize,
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
    // max/min as the runtime's Rectangle and BallInf projections write them (clamp differs on NaN).
    #[allow(clippy::manual_clamp)]
    fn augmented_cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        weights: AugmentedWeights<'_>,
        f1: &mut [f64],
        _: &mut [f64],
        g: &mut [f64],
    ) -> Result<Option<f64>, SolverError> {
        self.fused_calls += 1;
        let mut x = [0.0; N + 1];
        let f = rollout(u, p, &mut x);
        let mut w1 = [0.0; N];
        for k in 0..N {
            f1[k] = x[k + 1] * x[k + 1];
            let t = f1[k] + weights.y[k] / weights.c1[k];
            let w = weights.c1[k] * (t - t.max(LO).min(HI));
            w1[k] = if weights.soft {
                w.max(-BOUND).min(BOUND)
            } else {
                w
            };
        }
        rollout_adjoint(u, p, &x, &w1, g);
        Ok(Some(f))
    }
    fn cost_constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        _: &mut [f64],
    ) -> Result<Option<f64>, SolverError> {
        if !self.value_alone {
            return Ok(None);
        }
        self.value_calls += 1;
        let mut x = [0.0; N + 1];
        let f = rollout(u, p, &mut x);
        for k in 0..N {
            f1[k] = x[k + 1] * x[k + 1];
        }
        Ok(Some(f))
    }
}

fn sets() -> (Box<Rectangle>, Option<AlmSets>) {
    let u = Rectangle::new(Some(vec![-2.0; N]), Some(vec![2.0; N])).unwrap();
    let c = Rectangle::new(Some(vec![LO; N]), Some(vec![HI; N])).unwrap();
    let y = BallInf::new(None, BOUND).unwrap();
    (
        Box::new(u),
        Some(AlmSets {
            c: Box::new(c),
            y: Box::new(y),
        }),
    )
}

fn check_same_solves(settings: Settings) {
    let (u_a, alm_a) = sets();
    let (u_b, alm_b) = sets();
    let mut two = Optimizer::new(TwoCalls::default(), u_a, alm_a, settings).unwrap();
    let mut fused = Optimizer::new(Fused::default(), u_b, alm_b, settings).unwrap();
    let (u_c, alm_c) = sets();
    let value_alone = Fused {
        value_alone: true,
        ..Fused::default()
    };
    let mut value_too = Optimizer::new(value_alone, u_c, alm_c, settings).unwrap();
    let (mut u_two, mut u_fused, mut u_value) = ([0.3; N], [0.3; N], [0.3; N]);
    let mut warm: Option<(Vec<f64>, f64)> = None;
    // p far outside the ring pulls the states out of C: the band binds at every stage.
    for p in [[1.0], [0.8], [-0.6], [0.5]] {
        let (y0, c0) = match &warm {
            Some((y, c)) => (Some(y.clone()), Some(*c)),
            None => (None, None),
        };
        let a = two.solve(&p, &mut u_two, y0.as_deref(), c0).unwrap();
        let b = fused.solve(&p, &mut u_fused, y0.as_deref(), c0).unwrap();
        let v = value_too
            .solve(&p, &mut u_value, y0.as_deref(), c0)
            .unwrap();
        // ψ's value alone at ū: the same iterates (ψ is computed from the same f and F1).
        assert_eq!(v.num_inner_iterations, b.num_inner_iterations);
        assert_eq!(v.cost.to_bits(), b.cost.to_bits());
        assert_eq!(u_value, u_fused);
        assert_eq!(a.exit_status, ExitStatus::Converged, "{a:?}");
        assert_eq!(b.exit_status, a.exit_status);
        assert_eq!(b.num_inner_iterations, a.num_inner_iterations);
        assert_eq!(b.num_outer_iterations, a.num_outer_iterations);
        assert_eq!(b.cost.to_bits(), a.cost.to_bits());
        assert_eq!(b.penalty.to_bits(), a.penalty.to_bits());
        assert_eq!(u_fused, u_two);
        assert_eq!(fused.multipliers(), two.multipliers());
        // Feasible instance: every state ends in the band (to the constraint tolerance).
        let mut x = [0.0; N + 1];
        rollout(&u_two, &p, &mut x);
        for xk in &x[1..] {
            let sq = xk * xk;
            assert!((LO - 1e-5..=HI + 1e-5).contains(&sq), "x² = {sq}");
        }
        warm = Some((two.multipliers().to_vec(), a.penalty));
    }
    // The fused path evaluates once per point and never calls cost_gradient; the two-call
    // path calls both at each point, plus constraints where an outer iteration did not end
    // on its last evaluation.
    let f = fused.problem();
    assert!(f.fused_calls > 0);
    assert_eq!(f.inner.cost_calls, 0);
    assert_eq!(two.problem().cost_calls, f.fused_calls);
    assert_eq!(
        two.problem().constraints_calls - two.problem().cost_calls,
        f.inner.constraints_calls
    );
    // Where ψ's value alone will do (at ū, away from convergence, with a quasi-Newton step to
    // try), the gradient is not computed: some fused calls become value calls.
    let v = value_too.problem();
    assert!(v.value_calls > 0, "no value-only evaluation");
    assert!(
        v.fused_calls < f.fused_calls,
        "fused calls with value-only evaluations {} vs without {}",
        v.fused_calls,
        f.fused_calls
    );
    assert!(v.fused_calls + v.value_calls >= f.fused_calls);
}

#[test]
fn fused_alm_and_two_call_paths_give_the_same_solves() {
    check_same_solves(Settings {
        tolerance: 1e-8,
        delta_tolerance: 1e-7,
        max_outer_iterations: 40,
        ..Settings::default()
    });
}

#[test]
fn fused_alm_and_two_call_paths_give_the_same_solves_with_the_exact_penalty() {
    // Per-constraint penalties (box C and Y) and weights clipped to Y inside the fused call.
    check_same_solves(Settings {
        tolerance: 1e-8,
        delta_tolerance: 1e-7,
        initial_penalty: 10.0,
        penalty_update_factor: 5.0,
        max_outer_iterations: 40,
        exact_penalty: true,
        ..Settings::default()
    });
}
