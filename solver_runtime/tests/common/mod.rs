//! Problems given as plain functions, for the integration tests.
#![allow(dead_code)]

pub mod staged;

use atrgen_runtime::constraints::{BallInf, Rectangle};
use atrgen_runtime::{AlmSets, Dimensions, Optimizer, ProblemFunctions, Settings, SolverError};

/// f and grad = ∇f + J1ᵀ w1 + J2ᵀ w2, as in `ProblemFunctions::cost_gradient`.
pub type CostFn = fn(&[f64], &[f64], &[f64], &[f64], &mut [f64]) -> f64;
/// Writes F1 and F2.
pub type ConstraintsFn = fn(&[f64], &[f64], &mut [f64], &mut [f64]);

pub struct Fns {
    pub dims: Dimensions,
    pub cost: CostFn,
    pub constraints: ConstraintsFn,
    pub evaluations: usize,
}

impl Fns {
    pub fn new(
        n_u: usize,
        n_p: usize,
        n_f1: usize,
        n_f2: usize,
        cost: CostFn,
        constraints: ConstraintsFn,
    ) -> Self {
        Fns {
            dims: Dimensions {
                n_u,
                n_p,
                n_f1,
                n_f2,
            },
            cost,
            constraints,
            evaluations: 0,
        }
    }
    pub fn unconstrained(n_u: usize, n_p: usize, cost: CostFn) -> Self {
        Fns::new(n_u, n_p, 0, 0, cost, |_, _, _, _| {})
    }
}

impl ProblemFunctions for Fns {
    fn dimensions(&self) -> Dimensions {
        self.dims
    }
    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError> {
        (self.constraints)(u, p, f1, f2);
        Ok(())
    }
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        w1: &[f64],
        w2: &[f64],
        grad: &mut [f64],
    ) -> Result<f64, SolverError> {
        self.evaluations += 1;
        Ok((self.cost)(u, p, w1, w2, grad))
    }
}

/// Rosenbrock (a - x)² + b (y - x²)² with p = [a, b].
pub fn rosenbrock(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let (a, b) = (p[0], p[1]);
    let (x, y) = (u[0], u[1]);
    g[0] = -2.0 * (a - x) - 4.0 * b * x * (y - x * x);
    g[1] = 2.0 * b * (y - x * x);
    (a - x).powi(2) + b * (y - x * x).powi(2)
}

/// f(u, p) = ½‖u − p‖² with F1(u) = u ([`identity_f1`]): the ALM form of projecting p onto C.
pub fn projection_cost(u: &[f64], p: &[f64], w1: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    for i in 0..u.len() {
        g[i] = u[i] - p[i] + w1[i];
        f += 0.5 * (u[i] - p[i]).powi(2);
    }
    f
}

/// F1(u) = u.
pub fn identity_f1(u: &[f64], _: &[f64], f1: &mut [f64], _: &mut [f64]) {
    f1.copy_from_slice(u);
}

/// Projection of p onto the box [-1, 1]², the box as ALM constraints F1 = u ∈ C (a p outside it
/// takes several outer iterations), with per-constraint penalties (`exact_penalty`, C and Y
/// boxes) or one shared c.
pub fn projection_onto_a_box(exact_penalty: bool) -> Optimizer<Fns> {
    let u_set = Rectangle::new(Some(vec![-10.0; 2]), Some(vec![10.0; 2])).unwrap();
    let sets = AlmSets {
        c: Box::new(Rectangle::new(Some(vec![-1.0; 2]), Some(vec![1.0; 2])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    let s = Settings {
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        initial_penalty: 1.0,
        penalty_update_factor: 5.0,
        max_outer_iterations: 50,
        delta_tolerance: 1e-9,
        exact_penalty,
        ..Settings::default()
    };
    let fns = Fns::new(2, 2, 2, 0, projection_cost, identity_f1);
    Optimizer::new(fns, Box::new(u_set), Some(sets), s).unwrap()
}

/// Stages of [`rollout`], the small problem of the fused-evaluation tests (fused.rs, fused_alm.rs).
pub const ROLLOUT_STAGES: usize = 5;

/// x_0 = 0.45, x_{k+1} = x_k + 0.1 sin(u_k); returns f = Σ (x_{k+1} − p)² + 0.1 u_k². The tests'
/// constraints are the squares x_{k+1}² (as F1 in a band, or as F2 = x_{k+1}² − 0.25).
pub fn rollout(u: &[f64], p: &[f64], x: &mut [f64; ROLLOUT_STAGES + 1]) -> f64 {
    x[0] = 0.45;
    let mut f = 0.0;
    for k in 0..ROLLOUT_STAGES {
        x[k + 1] = x[k] + 0.1 * u[k].sin();
        f += (x[k + 1] - p[0]).powi(2) + 0.1 * u[k] * u[k];
    }
    f
}

/// ∇f + Jᵀ w, J the Jacobian of the constraints x_{k+1}² weighted by `w`, by the adjoint of [`rollout`].
pub fn rollout_adjoint(
    u: &[f64],
    p: &[f64],
    x: &[f64; ROLLOUT_STAGES + 1],
    w: &[f64],
    g: &mut [f64],
) {
    let mut lam = 0.0; // ∂(f + wᵀ constraints)/∂x_{k+1}, accumulated backwards
    for k in (0..ROLLOUT_STAGES).rev() {
        lam += 2.0 * (x[k + 1] - p[0]) + 2.0 * w[k] * x[k + 1];
        g[k] = lam * 0.1 * u[k].cos() + 0.2 * u[k];
    }
}

pub fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
