//! Where PANOC evaluates ∇ψ at the forward-backward point ū at once and where ψ's value alone:
//! at once where ū is certain to become the next iterate (the first iteration of an L-BFGS
//! solve has no pair to step with), its value alone where a direction may take the step
//! elsewhere. Either way the answer is the same; the order decides how many evaluations a
//! solve costs, which this test pins on a quadratic, evaluation by evaluation.

use atrgen_runtime::constraints::Rectangle;
use atrgen_runtime::{Dimensions, Optimizer, ProblemFunctions, Settings, SolverError};

const Z: [f64; 2] = [1.0, 2.0];

/// f(u) = 2 ‖u − z‖² (Hessian 4 I, so the finite-difference estimate of L is exact and no
/// step backtracks), u in [−5, 5]², recording every evaluation: the point and whether the
/// gradient was asked for.
#[derive(Default)]
struct Recorded {
    evaluations: Vec<([f64; 2], bool)>,
}

impl ProblemFunctions for Recorded {
    fn dimensions(&self) -> Dimensions {
        Dimensions {
            n_u: 2,
            n_p: 0,
            n_f1: 0,
            n_f2: 0,
        }
    }
    fn constraints(
        &mut self,
        _: &[f64],
        _: &[f64],
        _: &mut [f64],
        _: &mut [f64],
    ) -> Result<(), SolverError> {
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        _: &[f64],
        _: &[f64],
        _: &[f64],
        grad: &mut [f64],
    ) -> Result<f64, SolverError> {
        self.evaluations.push(([u[0], u[1]], true));
        for ((g, &ui), &zi) in grad.iter_mut().zip(u).zip(&Z) {
            *g = 4.0 * (ui - zi);
        }
        Ok(cost(u))
    }
    fn cost_constraints(
        &mut self,
        u: &[f64],
        _: &[f64],
        _: &mut [f64],
        _: &mut [f64],
    ) -> Result<Option<f64>, SolverError> {
        self.evaluations.push(([u[0], u[1]], false));
        Ok(Some(cost(u)))
    }
}

fn cost(u: &[f64]) -> f64 {
    u.iter()
        .zip(&Z)
        .map(|(&ui, &zi)| 2.0 * (ui - zi) * (ui - zi))
        .sum()
}

#[test]
fn the_first_forward_backward_point_is_evaluated_once_with_its_gradient_and_the_next_by_value() {
    let u_set = Rectangle::new(Some(vec![-5.0; 2]), Some(vec![5.0; 2])).unwrap();
    let mut opt = Optimizer::new(
        Recorded::default(),
        Box::new(u_set),
        None,
        Settings::default(),
    )
    .unwrap();
    let mut u = [0.0, 0.0];
    let status = opt.solve(&[], &mut u, None, None).unwrap();
    assert!(
        (u[0] - Z[0]).abs() < 1e-5 && (u[1] - Z[1]).abs() < 1e-5,
        "{u:?} {status:?}"
    );
    let seen = &opt.problem().evaluations;
    // u_0 and the finite-difference point for L, both with the gradient.
    assert!(seen[0].1 && seen[1].1, "{seen:?}");
    assert_eq!(seen[0].0, [0.0, 0.0]);
    // ū_0: no L-BFGS pair yet, so it is the next iterate; its gradient at once, and only once.
    let (u_bar, with_gradient) = seen[2];
    assert!(with_gradient, "ū_0 by value alone: {seen:?}");
    let again = seen.iter().filter(|(x, _)| *x == u_bar).count();
    assert_eq!(again, 1, "ū_0 evaluated {again} times: {seen:?}");
    // ū_1: a pair exists by the time the step is taken, so ψ(ū_1) alone first.
    assert!(!seen[3].1, "ū_1 with its gradient at once: {seen:?}");
}
