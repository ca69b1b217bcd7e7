//! A staged problem with a stage model, for the Gauss–Newton direction: a double integrator
//! (position, velocity; input acceleration) beside a heading integrator (heading; input turn
//! rate), x = (p, v, θ), u = (a, ω), over N stages of h = 0.1 s — the sizes of one unicycle
//! (nx = 3, nu = 2), so the runtime takes its compiled-size recursion —
//!
//! ```text
//! min ½ Σ_{k=1..N} (x_k − x_ref)ᵀ Q (x_k − x_ref) + ½ ρ Σ_k ‖u_k‖²
//! ```
//!
//! with p = (x_0, x_ref), optionally a position limit x_k,0 ≤ P_MAX as an F1 row (ALM) and a
//! speed limit max(0, x_k,1 − V_MAX) as an F2 row (penalty) at every stage k = 1..N. Linear
//! dynamics and a quadratic cost: the Gauss–Newton model is ψ's exact Hessian where no row
//! is active, so the direction is Newton's.

// Small dense matrices read best with indices.
#![allow(clippy::needless_range_loop)]

use atrgen_runtime::{Dimensions, ProblemFunctions, SolverError, StageLayout, StageModel};

pub const STAGES: usize = 6;
pub const NX: usize = 3;
pub const NU: usize = 2;
pub const N_U: usize = STAGES * NU;
pub const N_P: usize = 2 * NX;
const H: f64 = 0.1;
pub const Q: [f64; NX] = [10.0, 1.0, 2.0];
pub const RHO: f64 = 0.5;
pub const P_MAX: f64 = 0.3;
pub const V_MAX: f64 = 0.8;
const A: [[f64; NX]; NX] = [[1.0, H, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
const B: [[f64; NU]; NX] = [[0.5 * H * H, 0.0], [H, 0.0], [0.0, H]];

pub struct DoubleIntegrator {
    /// With the position row (F1) and the speed row (F2).
    pub limits: bool,
    /// Without the position row: a penalty-only problem (F2 alone), when `limits`.
    pub speed_only: bool,
    /// Gives the stage layout (false: a problem without one).
    pub staged: bool,
    /// Changes the layout it gives (for the tests of a layout that does not fit).
    pub edit_layout: fn(&mut StageLayout),
    pub evaluations: usize,
    /// Calls of `stage_model`.
    pub models: usize,
}

impl DoubleIntegrator {
    pub fn new(limits: bool) -> Self {
        DoubleIntegrator {
            limits,
            speed_only: false,
            staged: true,
            edit_layout: |_| {},
            evaluations: 0,
            models: 0,
        }
    }

    /// x_1 .. x_N for inputs u from p's x_0.
    pub fn rollout(u: &[f64], p: &[f64]) -> [[f64; NX]; STAGES] {
        let mut x = [p[0], p[1], p[2]];
        let mut xs = [[0.0; NX]; STAGES];
        for (k, uk) in u.chunks_exact(NU).enumerate() {
            let mut next = [0.0; NX];
            for (i, n) in next.iter_mut().enumerate() {
                *n = (0..NX).map(|j| A[i][j] * x[j]).sum::<f64>()
                    + (0..NU).map(|j| B[i][j] * uk[j]).sum::<f64>();
            }
            x = next;
            xs[k] = x;
        }
        xs
    }
}

impl ProblemFunctions for DoubleIntegrator {
    fn dimensions(&self) -> Dimensions {
        let rows = if self.limits { STAGES } else { 0 };
        Dimensions {
            n_u: N_U,
            n_p: N_P,
            n_f1: if self.speed_only { 0 } else { rows },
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
                if !self.speed_only {
                    f1[k] = x[0];
                }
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
        let mut lambda = [0.0; NX];
        for k in (0..STAGES).rev() {
            let mut dx = [0.0; NX];
            for i in 0..NX {
                let e = xs[k][i] - p[NX + i];
                f += 0.5 * Q[i] * e * e;
                dx[i] = Q[i] * e;
            }
            if self.limits {
                if !self.speed_only {
                    dx[0] += w1[k];
                }
                if xs[k][1] > V_MAX {
                    dx[1] += w2[k];
                }
            }
            let mut next = [0.0; NX];
            for (i, n) in next.iter_mut().enumerate() {
                *n = dx[i] + (0..NX).map(|j| A[j][i] * lambda[j]).sum::<f64>();
            }
            lambda = next;
            for j in 0..NU {
                let uj = u[k * NU + j];
                f += 0.5 * RHO * uj * uj;
                grad[k * NU + j] = RHO * uj + (0..NX).map(|i| B[i][j] * lambda[i]).sum::<f64>();
            }
        }
        Ok(f)
    }

    fn stage_layout(&self) -> Option<StageLayout> {
        let rows: Vec<usize> = if self.limits {
            (1..=STAGES).collect()
        } else {
            Vec::new()
        };
        self.staged.then(|| {
            let mut layout = StageLayout {
                stages: STAGES,
                nx: NX,
                nu: NU,
                f1_stages: if self.speed_only {
                    Vec::new()
                } else {
                    rows.clone()
                },
                f2_stages: rows,
            };
            (self.edit_layout)(&mut layout);
            layout
        })
    }

    fn stage_model(
        &mut self,
        u: &[f64],
        p: &[f64],
        model: &mut StageModel,
    ) -> Result<bool, SolverError> {
        self.models += 1;
        for k in 0..STAGES {
            for i in 0..NX {
                for j in 0..NX {
                    model.a[k * NX * NX + i * NX + j] = A[i][j];
                    model.q[k * NX * NX + i * NX + j] = if i == j { Q[i] } else { 0.0 };
                }
                for j in 0..NU {
                    model.b[k * NX * NU + i * NU + j] = B[i][j];
                }
            }
            for i in 0..NU {
                for j in 0..NU {
                    model.r[k * NU * NU + i * NU + j] = if i == j { RHO } else { 0.0 };
                }
            }
            model.s[k * NU * NX..(k + 1) * NU * NX].fill(0.0);
        }
        if self.limits {
            let xs = Self::rollout(u, p);
            let nz = NX + NU;
            for (k, x) in xs.iter().enumerate() {
                if !self.speed_only {
                    model.j1[nz * k..nz * (k + 1)].fill(0.0);
                    model.j1[nz * k] = 1.0;
                    model.f1[k] = x[0];
                }
                model.j2[nz * k..nz * (k + 1)].fill(0.0);
                model.j2[nz * k + 1] = if x[1] > V_MAX { 1.0 } else { 0.0 };
                model.f2[k] = (x[1] - V_MAX).max(0.0);
            }
        }
        Ok(true)
    }
}
