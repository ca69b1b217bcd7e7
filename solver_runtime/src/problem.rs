//! The problem interface the optimizer works on.

use crate::SolverError;

/// Sizes of a problem: decision variables, parameters, rows of F1 (ALM) and F2 (penalty).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dimensions {
    /// Number of decision variables (length of `u`).
    pub n_u: usize,
    /// Number of parameters (length of `p`).
    pub n_p: usize,
    /// Rows of `F1`, the constraints `F1(u, p) ∈ C` handled by the augmented Lagrangian method.
    pub n_f1: usize,
    /// Rows of `F2`, the constraints `F2(u, p) = 0` handled by the penalty method.
    pub n_f2: usize,
}

/// The outer loop's state that fixes ψ's F1 weights, for [`ProblemFunctions::augmented_cost_gradient`].
#[derive(Clone, Copy, Debug)]
pub struct AugmentedWeights<'a> {
    /// The multipliers y (len n_f1).
    pub y: &'a [f64],
    /// Each F1 constraint's penalty c1_k (len n_f1; all equal to the penalty c unless the
    /// optimizer keeps one per constraint).
    pub c1: &'a [f64],
    /// The penalty of F2.
    pub c2: f64,
    /// Whether the weights are projected onto Y (`Settings::exact_penalty`).
    pub soft: bool,
}

/// How a single-shooting problem's decision vector and constraint rows map to the stages of
/// its horizon: u = (u_0, …, u_{N−1}), x_0 fixed by p, x_{k+1} = step(x_k, u_k, p), and each
/// F1 / F2 row a function of one stage's (x_k, u_k). With it the optimizer can solve the
/// Gauss–Newton model of ψ by a Riccati recursion (`Settings::gauss_newton`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StageLayout {
    /// N, the number of stages (n_u = N · nu).
    pub stages: usize,
    /// States per stage.
    pub nx: usize,
    /// Inputs per stage.
    pub nu: usize,
    /// The stage (0..=N) of every F1 row, in row order.
    pub f1_stages: Vec<usize>,
    /// The stage (0..=N) of every F2 row, in row order.
    pub f2_stages: Vec<usize>,
}

/// The stage-wise model of a problem at a point u, as [`ProblemFunctions::stage_model`] writes
/// it. Every matrix is row-major; the lengths follow from the [`StageLayout`].
#[derive(Clone, Debug)]
pub struct StageModel {
    /// A_k = ∂x_{k+1}/∂x_k (nx × nx), k = 0..N−1.
    pub a: Vec<f64>,
    /// B_k = ∂x_{k+1}/∂u_k (nx × nu), k = 0..N−1.
    pub b: Vec<f64>,
    /// ∇²_xx of the cost terms of x_k (nx × nx), k = 1..N (the stage costs, then the terminal one).
    pub q: Vec<f64>,
    /// ∇²_uu of the stage cost k (nu × nu), k = 0..N−1.
    pub r: Vec<f64>,
    /// ∇²_ux of the stage cost k (nu × nx), k = 0..N−1.
    pub s: Vec<f64>,
    /// Each F1 row's gradient with respect to its stage's (x, u) (n_f1 × (nx + nu)).
    pub j1: Vec<f64>,
    /// Each F2 row's gradient with respect to its stage's (x, u) (n_f2 × (nx + nu)).
    pub j2: Vec<f64>,
    /// F1(u, p) and F2(u, p).
    pub f1: Vec<f64>,
    /// See `f1`.
    pub f2: Vec<f64>,
}

impl StageModel {
    /// Zeroed buffers for `layout`.
    pub fn new(layout: &StageLayout) -> Self {
        let (n, nx, nu) = (layout.stages, layout.nx, layout.nu);
        let z = |len: usize| vec![0.0; len];
        StageModel {
            a: z(n * nx * nx),
            b: z(n * nx * nu),
            q: z(n * nx * nx),
            r: z(n * nu * nu),
            s: z(n * nu * nx),
            j1: z(layout.f1_stages.len() * (nx + nu)),
            j2: z(layout.f2_stages.len() * (nx + nu)),
            f1: z(layout.f1_stages.len()),
            f2: z(layout.f2_stages.len()),
        }
    }

    /// The number of f64 held.
    pub fn floats(&self) -> usize {
        [
            &self.a, &self.b, &self.q, &self.r, &self.s, &self.j1, &self.j2, &self.f1, &self.f2,
        ]
        .iter()
        .map(|v| v.len())
        .sum()
    }
}

/// `min f(u,p)  s.t.  u ∈ U,  F1(u,p) ∈ C,  F2(u,p) = 0`.
///
/// For a problem with F1 (n_f1 > 0) the optimizer calls
/// [`augmented_cost_gradient`](Self::augmented_cost_gradient) once per point it evaluates, and
/// when that is not provided [`constraints`](Self::constraints) and then
/// [`cost_gradient`](Self::cost_gradient); for a penalty-only
/// problem (n_f1 = 0) it calls [`penalty_cost_gradient`](Self::penalty_cost_gradient) instead,
/// whose default does the same two calls. Where only ψ's value is needed it calls
/// [`cost_constraints`](Self::cost_constraints) if the problem provides it. All slices have the lengths given by
/// [`dimensions`](Self::dimensions).
pub trait ProblemFunctions {
    /// The sizes of the problem; must not change between calls.
    fn dimensions(&self) -> Dimensions;
    /// Writes F1(u,p) into `f1` (len n_f1) and F2(u,p) into `f2` (len n_f2).
    fn constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<(), SolverError>;
    /// Returns f(u,p) and writes grad = ∇f(u,p) + J_F1(u,p)ᵀ w1 + J_F2(u,p)ᵀ w2
    /// (w1 len n_f1, w2 len n_f2, grad len n_u).
    fn cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        w1: &[f64],
        w2: &[f64],
        grad: &mut [f64],
    ) -> Result<f64, SolverError>;
    /// For n_f1 = 0 only: returns (f(u,p), ‖F2(u,p)‖²), writes w2 = c·F2(u,p) (len n_f2) and
    /// grad = ∇f(u,p) + c·J_F2(u,p)ᵀ F2(u,p), the gradient of ψ = f + (c/2)‖F2‖².
    ///
    /// The default calls [`constraints`](Self::constraints) and then
    /// [`cost_gradient`](Self::cost_gradient) with w2 = c·F2; override it with a fused
    /// evaluation when the two share work (a generated solver computes the rollout once).
    fn penalty_cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        c: f64,
        w2: &mut [f64],
        grad: &mut [f64],
    ) -> Result<(f64, f64), SolverError> {
        self.constraints(u, p, &mut [], w2)?;
        let f2_sq = scale_penalty_weights(c, w2);
        let f = self.cost_gradient(u, p, &[], w2, grad)?;
        Ok((f, f2_sq))
    }
    /// f(u,p) with F1(u,p) in `f1` and F2(u,p) in `f2`, without any gradient: the optimizer
    /// calls it where it needs only the value of ψ (at the forward-backward point ū, whose
    /// gradient is needed only near convergence or when ū becomes the next iterate).
    ///
    /// The default returns `None` (not provided): the optimizer then evaluates ψ with its
    /// gradient there. A generated solver provides it (the rollout without its adjoint). Its f,
    /// F1 and F2 must equal, bit for bit, those of the gradient evaluations, so that ψ(ū) does
    /// not depend on which of them computed it.
    fn cost_constraints(
        &mut self,
        u: &[f64],
        p: &[f64],
        f1: &mut [f64],
        f2: &mut [f64],
    ) -> Result<Option<f64>, SolverError> {
        let _ = (u, p, f1, f2);
        Ok(None)
    }
    /// For n_f1 > 0, a fused evaluation of ψ when C and Y are boxes: returns `Some(f(u,p))`,
    /// writes F1(u,p) into `f1`, F2(u,p) into `f2` (unscaled) and grad = ∇f + J_F1ᵀ w1 +
    /// c2·J_F2ᵀ F2, with w1 = c1 ∘ (t − Π_C t), t = F1 + y/c1 (element-wise), then projected
    /// onto Y when `soft`: the weights the optimizer itself derives from `f1` afterwards, so the
    /// implementation must use the C and Y the optimizer was given.
    ///
    /// The default returns `None` (not provided): the optimizer then calls
    /// [`constraints`](Self::constraints) and [`cost_gradient`](Self::cost_gradient). A generated
    /// solver provides it, computing the rollout once for F1, f and ∇ψ.
    fn augmented_cost_gradient(
        &mut self,
        u: &[f64],
        p: &[f64],
        weights: AugmentedWeights<'_>,
        f1: &mut [f64],
        f2: &mut [f64],
        grad: &mut [f64],
    ) -> Result<Option<f64>, SolverError> {
        let _ = (u, p, weights, f1, f2, grad);
        Ok(None)
    }
    /// The stage structure, for the Gauss–Newton direction; `None` (the default) when the
    /// problem has none. Called once, by [`Optimizer::new`](crate::Optimizer::new).
    fn stage_layout(&self) -> Option<StageLayout> {
        None
    }
    /// Writes the stage-wise model at u into `model` (buffers from [`StageModel::new`] for
    /// [`stage_layout`](Self::stage_layout)) and returns `true`; the default returns `false`
    /// (not provided). A generated solver provides both when built with `gauss_newton`.
    fn stage_model(
        &mut self,
        u: &[f64],
        p: &[f64],
        model: &mut StageModel,
    ) -> Result<bool, SolverError> {
        let _ = (u, p, model);
        Ok(false)
    }
}

/// Turns F2 into the penalty weights c·F2 in place and returns ‖F2‖² (taken before scaling).
///
/// For implementations of [`ProblemFunctions::penalty_cost_gradient`] whose fused evaluation
/// writes F2: the optimizer's own two-call path uses exactly this arithmetic.
pub fn scale_penalty_weights(c: f64, f2: &mut [f64]) -> f64 {
    let mut f2_sq = 0.0;
    for v in f2.iter_mut() {
        f2_sq += *v * *v;
        *v *= c;
    }
    f2_sq
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_model_holds_every_block_of_its_layout() {
        // N = 4 stages of 3 states and 2 inputs; three F1 rows and one F2 row.
        let layout = StageLayout {
            stages: 4,
            nx: 3,
            nu: 2,
            f1_stages: vec![1, 2, 4],
            f2_stages: vec![0],
        };
        let model = StageModel::new(&layout);
        let per_stage = 3 * 3 + 3 * 2 + 3 * 3 + 2 * 2 + 2 * 3; // A, B, Q, R, S
        let rows = (3 + 1) * (3 + 2) + 3 + 1; // J1, J2, F1, F2
        assert_eq!(model.floats(), 4 * per_stage + rows);
    }
}
