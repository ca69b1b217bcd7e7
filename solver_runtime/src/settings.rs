//! Solver settings with Optimization Engine's defaults (IFAC 2020) and their validation.

use crate::SolverError;
use std::time::Duration;

/// Tolerances, penalty schedule and budgets of a solve.
///
/// Build it with [`Settings::default`] and change fields; [`crate::Optimizer::new`] calls
/// [`Settings::validate`], so an out-of-range value is reported at construction, never during a solve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settings {
    /// Final inner tolerance on the fixed-point residual and the AKKT measure (inf-norm), > 0.
    pub tolerance: f64,
    /// Tolerance on `‖F2‖` and `‖Δy‖/c`, > 0.
    pub delta_tolerance: f64,
    /// Inner tolerance of the first outer iteration, ≥ `tolerance`.
    pub initial_tolerance: f64,
    /// The inner tolerance is multiplied by this after every outer iteration (down to `tolerance`), in (0, 1].
    pub tolerance_update_factor: f64,
    /// Penalty parameter `c` of the first outer iteration (unless `c0` is given to `solve`), > 0.
    pub initial_penalty: f64,
    /// `c` is multiplied by this when the constraint violation did not decrease enough, > 1.
    pub penalty_update_factor: f64,
    /// Sufficient decrease required of `‖F2‖` and `‖Δy‖` per outer iteration, in (0, 1).
    pub sufficient_decrease_coefficient: f64,
    /// Maximum number of outer iterations, in [1, 1e6].
    pub max_outer_iterations: usize,
    /// Maximum number of PANOC iterations per inner problem, in [1, 1e8].
    pub max_inner_iterations: usize,
    /// Wall-clock budget of one solve, in (0, 1e9] seconds.
    pub max_duration: Duration,
    /// Number of L-BFGS pairs kept, in [1, 1000].
    pub lbfgs_memory: usize,
    /// Read the multiplier set Y as the weight of an exact penalty: `F1 ∈ C` becomes the soft
    /// constraint of `min f + σ_Y(z)  s.t.  F1 − z ∈ C` (σ_Y the support function, ρ‖z‖₁ for
    /// `BallInf(ρ)`). Where C is reachable and Y holds the optimal multipliers the solution is the
    /// hard one; where it is not, the least violation in that weighted sense is found and the solve
    /// converges instead of raising the penalty forever. `false`: Y only bounds the multipliers.
    pub exact_penalty: bool,
    /// Take PANOC's steps along the Gauss–Newton direction of ψ instead of L-BFGS: the
    /// quadratic model of the stage costs and of the active constraint terms through the
    /// linearised dynamics, solved by a Riccati recursion over the stages with the inputs at
    /// the bounds of U fixed. Needs a problem with a [`crate::StageLayout`] and a box U.
    pub gauss_newton: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            tolerance: 1e-4,
            delta_tolerance: 1e-4,
            initial_tolerance: 1e-4,
            tolerance_update_factor: 0.1,
            initial_penalty: 1.0,
            penalty_update_factor: 1.75,
            sufficient_decrease_coefficient: 0.1,
            max_outer_iterations: 10,
            max_inner_iterations: 500,
            max_duration: Duration::from_secs(5),
            lbfgs_memory: 10,
            exact_penalty: false,
            gauss_newton: false,
        }
    }
}

fn invalid(field: &'static str, value: f64, expected: &'static str) -> SolverError {
    SolverError::InvalidSettings {
        field,
        value,
        expected,
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), SolverError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, value, "a finite number > 0"))
    }
}

fn count_in(
    field: &'static str,
    value: usize,
    max: usize,
    expected: &'static str,
) -> Result<(), SolverError> {
    if (1..=max).contains(&value) {
        Ok(())
    } else {
        Err(invalid(field, value as f64, expected))
    }
}

impl Settings {
    /// Checks every field against its range (see the field docs); the error names the field.
    pub fn validate(&self) -> Result<(), SolverError> {
        positive("tolerance", self.tolerance)?;
        positive("delta_tolerance", self.delta_tolerance)?;
        positive("initial_tolerance", self.initial_tolerance)?;
        if self.initial_tolerance < self.tolerance {
            return Err(invalid(
                "initial_tolerance",
                self.initial_tolerance,
                "a number >= tolerance",
            ));
        }
        let f = self.tolerance_update_factor;
        if !(f > 0.0 && f <= 1.0) {
            return Err(invalid("tolerance_update_factor", f, "a number in (0, 1]"));
        }
        positive("initial_penalty", self.initial_penalty)?;
        let r = self.penalty_update_factor;
        if !(r.is_finite() && r > 1.0) {
            return Err(invalid("penalty_update_factor", r, "a finite number > 1"));
        }
        let s = self.sufficient_decrease_coefficient;
        if !(s > 0.0 && s < 1.0) {
            return Err(invalid(
                "sufficient_decrease_coefficient",
                s,
                "a number in (0, 1)",
            ));
        }
        count_in(
            "max_outer_iterations",
            self.max_outer_iterations,
            1_000_000,
            "an integer in [1, 1000000]",
        )?;
        count_in(
            "max_inner_iterations",
            self.max_inner_iterations,
            100_000_000,
            "an integer in [1, 100000000]",
        )?;
        let d = self.max_duration.as_secs_f64();
        if self.max_duration.is_zero() || d > 1e9 {
            return Err(invalid("max_duration", d, "a duration in (0, 1e9] seconds"));
        }
        count_in(
            "lbfgs_memory",
            self.lbfgs_memory,
            1000,
            "an integer in [1, 1000]",
        )?;
        Ok(())
    }
}
