//! What a solve reports when it returns without error.

use std::fmt;
use std::time::Duration;

/// How a solve ended. `Display` prints the variant name, as Optimization Engine's servers do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExitStatus {
    /// Every tolerance was met.
    Converged,
    /// The outer (or, at the last outer iteration, the inner) iteration budget ran out.
    NotConvergedIterations,
    /// `max_duration` passed; the best point seen is returned.
    NotConvergedOutOfTime,
}

impl fmt::Display for ExitStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ExitStatus::Converged => "Converged",
            ExitStatus::NotConvergedIterations => "NotConvergedIterations",
            ExitStatus::NotConvergedOutOfTime => "NotConvergedOutOfTime",
        })
    }
}

/// Outcome and figures of one [`crate::Optimizer::solve`].
#[derive(Clone, Copy, Debug)]
pub struct SolverStatus {
    /// How the solve ended.
    pub exit_status: ExitStatus,
    /// Outer (penalty / ALM) iterations performed.
    pub num_outer_iterations: usize,
    /// PANOC iterations summed over all outer iterations.
    pub num_inner_iterations: usize,
    /// Infinity norm of the fixed-point residual `(u - ū)/γ` at the returned point.
    pub last_problem_norm_fpr: f64,
    /// `‖y⁺ - y‖₂ / c` of the last multiplier update, y⁺ taken before the projection onto Y,
    /// i.e. `‖F1 − Π_C(F1 + y/c)‖₂` (0 without F1).
    pub delta_y_norm_over_c: f64,
    /// `‖F2(u, p)‖₂` at the returned point (0 without F2).
    pub f2_norm: f64,
    /// Wall-clock time of the solve.
    pub solve_time: Duration,
    /// The penalty parameter `c` used in the last inner problem.
    pub penalty: f64,
    /// `f(u, p)` at the returned point.
    pub cost: f64,
}
