//! A staged problem with a stage model, for the Gauss–Newton direction: a double integrator
//! x = (position, velocity), u = acceleration, over N stages of h = 0.1 s,
//!
//! ```text
//! min ½ Σ_{k=1..N} (x_k − x_ref)ᵀ Q (x_k − x_ref) + ½ ρ Σ_k u_k²
//! ```
//!
//! with p = (x_0, x_ref), optionally a position limit x_k,0 ≤ P_MAX as an F1 row (ALM) and a
//! speed limit max(0, x_k,1 − V_MAX) as an F2 row (penalty) at every stage k = 1..N. Linear
//! dynamics and a quadratic cost: the Gauss–Newton model is ψ's exact Hessian where no row
//! is active, so the direction is Newton's.

use atrgen_runtime::{Dimensions, ProblemFunctions, SolverError, StageLayout, StageModel};

pub const STAGES: usize = 6;
const H: f64 = 0.1;
pub const Q: [f64; 2] = [10.0, 1.0];
pub const RHO: f64 = 0.5;
pub const P_MAX: f64 = 0.3;
pub const V_MAX: f64 = 0.8;
const A: [[f64; 2]; 2] = [[1.0, H], [0.0, 1.0]];
const B: [f64; 2] = [0.5 * H * H, H];

pub struct DoubleIntegrator {
    /// With the position row (F1) and the speed row (F2).
    pub limits: bool,
    /// Gives the stage layout (false: a problem without one).
    pub staged: bool,
    pub evaluations: usize,
}

impl DoubleIntegrator {
    pub fn new(limits: bool) -> Self {
        DoubleIntegrator {
            limits,
            staged: true,
            evaluations: 0,
        }
    }

    /// x_1 .. x_N for inputs u from p's x_0.
    pub fn rollout(u: &[f64], p: &[f64]) -> [[f64; 2]; STAGES] {
        let mut x = [p[0], p[1]];
        let mut xs = [[0.0; 2]; STAGES];
        for (k, &uk) in u.iter().enumerate() {
            x = [
                A[0][0] * x[0] + A[0][1] * x[1] + B[0] * uk,
                A[1][0] * x[0] + A[1][1] * x[1] + B[1] * uk,
            ];
            xs[k] = x;
        }
        xs
    }
}

impl ProblemFunctions for DoubleIntegrator {
    fn dimensions(&self) -> Dimensions {
        let rows = if self.limits { STAGES } else { 0 };
        Dimensions {
            n_u: STAGES,
            n_p: 4,
            n_f1: rows,
            n_f2: rows,
        }
    }

    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError> {
        if self.limits {
            for (k, x) in Self::rollout(u, p).iter().enumerate() {
                f1[k] = x[0];
                f2[k] = (x[1] - V_MAX).max(0.0);
            }
        }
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
        let xs = Self::rollout(u, p);
        let mut f = 0.0;
        // Adjoint sweep: λ_k = ∂(cost + w·F)/∂x_k + Aᵀ λ_{k+1}, ∂/∂u_k = ρ u_k + Bᵀ λ_{k+1}.
        let mut lambda = [0.0; 2];
        for k in (0..STAGES).rev() {
            let e = [xs[k][0] - p[2], xs[k][1] - p[3]];
            f += 0.5 * (Q[0] * e[0] * e[0] + Q[1] * e[1] * e[1]) + 0.5 * RHO * u[k] * u[k];
            let mut dx = [Q[0] * e[0], Q[1] * e[1]];
            if self.limits {
                dx[0] += w1[k];
                if xs[k][1] > V_MAX {
                    dx[1] += w2[k];
                }
            }
            lambda = [
                dx[0] + A[0][0] * lambda[0] + A[1][0] * lambda[1],
                dx[1] + A[0][1] * lambda[0] + A[1][1] * lambda[1],
            ];
            grad[k] = RHO * u[k] + B[0] * lambda[0] + B[1] * lambda[1];
        }
        Ok(f)
    }

    fn stage_layout(&self) -> Option<StageLayout> {
        let rows: Vec<usize> = if self.limits {
            (1..=STAGES).collect()
        } else {
            Vec::new()
        };
        self.staged.then(|| StageLayout {
            stages: STAGES,
            nx: 2,
            nu: 1,
            f1_stages: rows.clone(),
            f2_stages: rows,
        })
    }

    fn stage_model(
        &mut self,
        u: &[f64],
        p: &[f64],
        model: &mut StageModel,
    ) -> Result<bool, SolverError> {
        for k in 0..STAGES {
            model.a[4 * k..4 * k + 4].copy_from_slice(&[A[0][0], A[0][1], A[1][0], A[1][1]]);
            model.b[2 * k..2 * k + 2].copy_from_slice(&B);
            model.q[4 * k..4 * k + 4].copy_from_slice(&[Q[0], 0.0, 0.0, Q[1]]);
            model.r[k] = RHO;
            model.s[2 * k..2 * k + 2].fill(0.0);
        }
        if self.limits {
            let xs = Self::rollout(u, p);
            for (k, x) in xs.iter().enumerate() {
                model.j1[3 * k..3 * k + 3].copy_from_slice(&[1.0, 0.0, 0.0]);
                let active = if x[1] > V_MAX { 1.0 } else { 0.0 };
                model.j2[3 * k..3 * k + 3].copy_from_slice(&[0.0, active, 0.0]);
                model.f1[k] = x[0];
                model.f2[k] = (x[1] - V_MAX).max(0.0);
            }
        }
        Ok(true)
    }
}
