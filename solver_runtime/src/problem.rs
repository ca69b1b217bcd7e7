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

/// `min f(u,p)  s.t.  u ∈ U,  F1(u,p) ∈ C,  F2(u,p) = 0`.
///
/// The optimizer calls [`constraints`](Self::constraints) and then
/// [`cost_gradient`](Self::cost_gradient) once per point it evaluates; all slices have the
/// lengths given by [`dimensions`](Self::dimensions).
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
}
