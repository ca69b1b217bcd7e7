//! Every buffer PANOC needs, allocated once.

use crate::lbfgs::Lbfgs;

/// Vectors of length n_u held by the cache (the L-BFGS memory comes on top).
pub(crate) const VECTORS: usize = 13;

/// Working memory of the inner solver for n_u decision variables.
#[derive(Debug)]
pub(crate) struct PanocCache {
    /// Current iterate u (on entry the initial guess, on exit the solution).
    pub(crate) u: Vec<f64>,
    /// ∇ψ(u).
    pub(crate) grad: Vec<f64>,
    /// Forward-backward point ū = Π_U(u − γ∇ψ(u)).
    pub(crate) u_bar: Vec<f64>,
    /// ∇ψ(ū).
    pub(crate) grad_bar: Vec<f64>,
    /// Fixed-point residual R = (u − ū)/γ.
    pub(crate) r: Vec<f64>,
    /// Previous iterate and residual, for the L-BFGS pair.
    pub(crate) u_prev: Vec<f64>,
    pub(crate) r_prev: Vec<f64>,
    /// The direction d of the line search: L-BFGS's H R, or the Newton-type one.
    pub(crate) d: Vec<f64>,
    /// Line-search candidate and its gradient, forward-backward point and residual.
    pub(crate) u_trial: Vec<f64>,
    pub(crate) grad_trial: Vec<f64>,
    pub(crate) u_bar_trial: Vec<f64>,
    pub(crate) r_trial: Vec<f64>,
    /// Best forward-backward point seen, returned on early exit.
    pub(crate) best_u: Vec<f64>,
    pub(crate) lbfgs: Lbfgs,
    /// ψ(u) after a converged inner solve, whose ∇ψ(u) is then in `grad`: the next inner solve
    /// starts from it without evaluating again when ψ has not changed.
    pub(crate) psi: f64,
    /// The Lipschitz estimate L and step γ that solve ended with (valid along its path).
    pub(crate) lip: f64,
    pub(crate) gamma: f64,
}

impl PanocCache {
    pub(crate) fn new(n: usize, memory: usize) -> Self {
        let v = || vec![0.0; n];
        PanocCache {
            u: v(),
            grad: v(),
            u_bar: v(),
            grad_bar: v(),
            r: v(),
            u_prev: v(),
            r_prev: v(),
            d: v(),
            u_trial: v(),
            grad_trial: v(),
            u_bar_trial: v(),
            r_trial: v(),
            best_u: v(),
            lbfgs: Lbfgs::new(n, memory),
            psi: f64::NAN,
            lip: f64::NAN,
            gamma: f64::NAN,
        }
    }

    /// Floats held, L-BFGS memory included.
    pub(crate) fn floats(&self) -> usize {
        VECTORS * self.u.len() + self.lbfgs.floats()
    }
}
