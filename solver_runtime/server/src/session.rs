//! One connection's solver, created on its first `Run`, and the warm start carried from one `Run`
//! to the next.
//!
//! Public so the in-process Python bindings (`atrgen_python`) solve through the same checks, error
//! codes, messages and warm-start rules as a server connection: a binding object is one session.

use std::sync::{Mutex, MutexGuard, PoisonError};

use atrgen_runtime::{check_len, Optimizer, ProblemFunctions, SolverError, SolverStatus};

use crate::protocol::{
    first_non_finite, solver_failed, write_success, RequestError, RunRequest,
    ERROR_INITIAL_GUESS_LENGTH, ERROR_MULTIPLIERS_LENGTH, ERROR_PARAMETER_LENGTH,
};

/// How the server builds a solver (when no spare one is at hand).
pub type MakeSolver<P> = dyn Fn() -> Result<Optimizer<P>, SolverError> + Send + Sync;

/// Where connections get their solvers. A connection's solver is handed back when it closes and reused
/// by a later one: a solve depends only on its request and the warm start the connection passes in
/// (the optimizer resets its own state at the start of every solve), so nothing crosses connections,
/// and a one-shot connection does not pay for allocating and checking a solver.
pub struct Solvers<P: ProblemFunctions> {
    make: Box<MakeSolver<P>>,
    spare: Mutex<Vec<Optimizer<P>>>,
    max_spare: usize,
}

impl<P: ProblemFunctions> Solvers<P> {
    /// Solvers made by `make`, keeping at most `max_spare` handed-back ones for reuse.
    pub fn new(make: Box<MakeSolver<P>>, max_spare: usize) -> Self {
        Solvers {
            make,
            spare: Mutex::new(Vec::new()),
            max_spare,
        }
    }

    fn spare(&self) -> MutexGuard<'_, Vec<Optimizer<P>>> {
        // A Vec's push and pop leave it consistent even if a holder panicked.
        self.spare.lock().unwrap_or_else(PoisonError::into_inner)
    }

    fn take(&self) -> Result<Optimizer<P>, SolverError> {
        let spare = self.spare().pop();
        match spare {
            Some(solver) => Ok(solver),
            None => (self.make)(),
        }
    }

    fn give_back(&self, solver: Optimizer<P>) {
        let mut spare = self.spare();
        if spare.len() < self.max_spare {
            spare.push(solver);
        }
    }
}

/// Error `code` unless the vector `name`, if given, has `expected` entries (the runtime's
/// [`check_len`], with the protocol's code and wording).
fn check_length(
    name: &'static str,
    code: u16,
    given: Option<&[f64]>,
    expected: usize,
) -> Result<(), RequestError> {
    let got = given.map_or(expected, <[f64]>::len);
    check_len(name, expected, got).map_err(|_| RequestError {
        code,
        message: format!("wrong length of {name}: provided {got}, expected {expected}"),
    })
}

/// The inputs of one solve, borrowed: the fields of a `Run` request.
#[derive(Clone, Copy, Debug, Default)]
pub struct SolveInputs<'a> {
    /// The parameter vector.
    pub parameter: &'a [f64],
    /// Initial guess of the decision vector; the previous solution when `None`.
    pub initial_guess: Option<&'a [f64]>,
    /// Initial Lagrange multipliers; the previous ones (if any) when `None`.
    pub initial_lagrange_multipliers: Option<&'a [f64]>,
    /// Initial penalty parameter; when `None`, see [`warm_penalty`].
    pub initial_penalty: Option<f64>,
}

impl RunRequest {
    /// This request's fields as [`SolveInputs`].
    pub fn inputs(&self) -> SolveInputs<'_> {
        SolveInputs {
            parameter: &self.parameter,
            initial_guess: self.initial_guess.as_deref(),
            initial_lagrange_multipliers: self.initial_lagrange_multipliers.as_deref(),
            initial_penalty: self.initial_penalty,
        }
    }
}

/// A successful solve: its status, solution and multipliers (borrowed from the session).
#[derive(Clone, Copy, Debug)]
pub struct Solved<'a> {
    /// Exit status, iterations, residuals, time, penalty and cost.
    pub status: SolverStatus,
    /// The solution (also the next solve's default initial guess).
    pub solution: &'a [f64],
    /// The Lagrange multipliers of F1 (also the next solve's default).
    pub multipliers: &'a [f64],
}

/// The solver of one connection and its warm-start state.
pub struct Session<P: ProblemFunctions> {
    solver: Option<Optimizer<P>>,
    /// Previous solution (zeros before the first solve): the default initial guess.
    warm_u: Vec<f64>,
    /// Previous multipliers, valid when `have_warm_y`.
    warm_y: Vec<f64>,
    have_warm_y: bool,
    /// Previous final penalty (the next solve starts there only without F1, see [`warm_penalty`]).
    warm_penalty: Option<f64>,
    /// Work vector handed to the solver, committed to `warm_u` only on success.
    work_u: Vec<f64>,
}

/// The penalty a warm-started solve starts from when the request gives none: the previous solve's
/// final penalty for a penalty-only problem (n_f1 = 0), where c is what holds the constraints; with
/// F1 (ALM) the carried multipliers hold that information, so the solver's own initial penalty is
/// used. Carrying an ALM penalty would start every row at the largest per-constraint penalty of the
/// previous solve: after one step where the band or a clearance was out of reach that is 1e8–1e11,
/// and the following solves stay ill-conditioned (docs/BENCHMARKS.md, "Fleets").
pub fn warm_penalty(n_f1: usize, previous: Option<f64>) -> Option<f64> {
    previous.filter(|_| n_f1 == 0)
}

impl<P: ProblemFunctions> Default for Session<P> {
    fn default() -> Self {
        Self::new()
    }
}

impl<P: ProblemFunctions> Session<P> {
    /// A session without a solver yet: the first solve creates it.
    pub fn new() -> Self {
        Session {
            solver: None,
            warm_u: Vec::new(),
            warm_y: Vec::new(),
            have_warm_y: false,
            warm_penalty: None,
            work_u: Vec::new(),
        }
    }

    /// Hands the solver (if any) back for a later connection.
    pub(crate) fn close(&mut self, solvers: &Solvers<P>) {
        if let Some(solver) = self.solver.take() {
            solvers.give_back(solver);
        }
    }

    /// Drops the solver (after a panic it may be half-updated); the next `Run` builds a fresh one.
    pub fn reset(&mut self) {
        self.solver = None;
        self.have_warm_y = false;
        self.warm_penalty = None;
    }

    /// Solves `run` and appends the success reply to `out`; an error is returned for the caller to write.
    pub(crate) fn run(
        &mut self,
        run: &RunRequest,
        solvers: &Solvers<P>,
        out: &mut Vec<u8>,
    ) -> Result<(), RequestError> {
        let solved = self.solve(run.inputs(), solvers)?;
        write_success(out, &solved.status, solved.solution, solved.multipliers)
    }

    /// Solves with `inputs` (creating the solver on first use): the lengths are checked in the order
    /// of docs/PROTOCOL.md (codes 3003, 1600, 1700), a failed or non-finite solve is code 2000, and
    /// only a successful solve becomes the warm start of the next.
    pub fn solve(
        &mut self,
        inputs: SolveInputs<'_>,
        solvers: &Solvers<P>,
    ) -> Result<Solved<'_>, RequestError> {
        if self.solver.is_none() {
            let solver = solvers
                .take()
                .map_err(|e| solver_failed(format!("could not create the solver: {e}")))?;
            let dims = solver.dimensions();
            self.warm_u = vec![0.0; dims.n_u];
            self.work_u = vec![0.0; dims.n_u];
            self.warm_y = vec![0.0; dims.n_f1];
            self.have_warm_y = false;
            self.warm_penalty = None;
            self.solver = Some(solver);
        }
        let solver = match self.solver.as_mut() {
            Some(solver) => solver,
            None => return Err(solver_failed("the solver is not available".to_string())),
        };
        let dims = solver.dimensions();
        // The order documented in docs/PROTOCOL.md: parameter, initial guess, multipliers.
        check_length(
            "parameter",
            ERROR_PARAMETER_LENGTH,
            Some(inputs.parameter),
            dims.n_p,
        )?;
        check_length(
            "initial_guess",
            ERROR_INITIAL_GUESS_LENGTH,
            inputs.initial_guess,
            dims.n_u,
        )?;
        check_length(
            "initial_lagrange_multipliers",
            ERROR_MULTIPLIERS_LENGTH,
            inputs.initial_lagrange_multipliers,
            dims.n_f1,
        )?;
        match inputs.initial_guess {
            Some(u0) => self.work_u.copy_from_slice(u0),
            None => self.work_u.copy_from_slice(&self.warm_u),
        }
        let y0: Option<&[f64]> = match inputs.initial_lagrange_multipliers {
            Some(y0) => Some(y0),
            None if self.have_warm_y => Some(&self.warm_y),
            None => None,
        };
        let c0 = inputs
            .initial_penalty
            .or(warm_penalty(dims.n_f1, self.warm_penalty));
        // A Run that gives no initial values continues this session's previous solve (its step
        // size and curvature too, `Optimizer::solve_continued`); one that gives any starts from
        // what it gives, so its answer depends on the request alone.
        let continues = self.have_warm_y
            && inputs.initial_guess.is_none()
            && inputs.initial_lagrange_multipliers.is_none()
            && inputs.initial_penalty.is_none();
        let result = if continues {
            solver.solve_continued(inputs.parameter, &mut self.work_u, y0, c0)
        } else {
            solver.solve(inputs.parameter, &mut self.work_u, y0, c0)
        };
        let status = result.map_err(|e| solver_failed(format!("solver failed: {e}")))?;
        let multipliers = solver.multipliers();
        if multipliers.len() != dims.n_f1 {
            return Err(solver_failed(format!(
                "solver returned {} multipliers, expected {}",
                multipliers.len(),
                dims.n_f1
            )));
        }
        if let Some(what) = first_non_finite(&status, &self.work_u, multipliers) {
            return Err(solver_failed(format!(
                "solver failed: non-finite {what} in the result"
            )));
        }
        // Commit the warm start only after a successful solve.
        self.warm_u.copy_from_slice(&self.work_u);
        self.warm_y.copy_from_slice(multipliers);
        self.have_warm_y = true;
        self.warm_penalty = Some(status.penalty);
        Ok(Solved {
            status,
            solution: &self.warm_u,
            multipliers: &self.warm_y,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use atrgen_runtime::constraints::Rectangle;
    use atrgen_runtime::{Dimensions, Settings};

    /// min Σ (u_i - p_i)² over the box [-1, 1]²: the solution is p clipped to the box.
    struct Distance;

    impl ProblemFunctions for Distance {
        fn dimensions(&self) -> Dimensions {
            Dimensions {
                n_u: 2,
                n_p: 2,
                n_f1: 0,
                n_f2: 0,
            }
        }
        fn constraints(
            &mut self,
            _u: &[f64],
            _p: &[f64],
            _f1: &mut [f64],
            _f2: &mut [f64],
        ) -> Result<(), SolverError> {
            Ok(())
        }
        fn cost_gradient(
            &mut self,
            u: &[f64],
            p: &[f64],
            _w1: &[f64],
            _w2: &[f64],
            grad: &mut [f64],
        ) -> Result<f64, SolverError> {
            let mut cost = 0.0;
            for i in 0..2 {
                grad[i] = 2.0 * (u[i] - p[i]);
                cost += (u[i] - p[i]) * (u[i] - p[i]);
            }
            Ok(cost)
        }
    }

    fn make() -> Result<Optimizer<Distance>, SolverError> {
        let bounds = Rectangle::new(Some(vec![-1.0; 2]), Some(vec![1.0; 2]))?;
        Optimizer::new(Distance, Box::new(bounds), None, Settings::default())
    }

    #[test]
    fn checks_lengths_in_protocol_order_and_warm_starts_from_successes_only() {
        let mut session = Session::new();
        let inputs = |parameter| SolveInputs {
            parameter,
            ..SolveInputs::default()
        };
        let make = Solvers::new(Box::new(make), 0);
        let solved = session.solve(inputs(&[0.25, 3.0]), &make).unwrap();
        assert!((solved.solution[0] - 0.25).abs() < 1e-6 && solved.solution[1] == 1.0);
        assert!(solved.status.num_inner_iterations > 0 && solved.multipliers.is_empty());
        // Wrong lengths: the parameter is checked first, then the initial guess, then the multipliers.
        let bad = SolveInputs {
            parameter: &[1.0],
            initial_guess: Some(&[0.0; 3]),
            initial_lagrange_multipliers: Some(&[0.0]),
            initial_penalty: None,
        };
        let error = session.solve(bad, &make).unwrap_err();
        assert_eq!(error.code, ERROR_PARAMETER_LENGTH);
        assert_eq!(
            error.message,
            "wrong length of parameter: provided 1, expected 2"
        );
        let error = session
            .solve(
                SolveInputs {
                    parameter: &[0.0; 2],
                    ..bad
                },
                &make,
            )
            .unwrap_err();
        assert_eq!(
            (error.code, error.message.as_str()),
            (
                ERROR_INITIAL_GUESS_LENGTH,
                "wrong length of initial_guess: provided 3, expected 2"
            )
        );
        let error = session
            .solve(
                SolveInputs {
                    parameter: &[0.0; 2],
                    initial_guess: None,
                    ..bad
                },
                &make,
            )
            .unwrap_err();
        assert_eq!(error.code, ERROR_MULTIPLIERS_LENGTH);
        // The failures left the warm start alone: the same problem again starts at its solution.
        let again = session.solve(inputs(&[0.25, 3.0]), &make).unwrap();
        assert_eq!(again.status.num_inner_iterations, 0);
        // reset() forgets it: the first solve's work again.
        session.reset();
        let fresh = session.solve(inputs(&[0.25, 3.0]), &make).unwrap();
        assert!(fresh.status.num_inner_iterations > 0);
    }

    #[test]
    fn a_solver_that_cannot_be_made_is_error_2000() {
        let mut session: Session<Distance> = Session::new();
        let fail = || -> Result<Optimizer<Distance>, SolverError> {
            Optimizer::new(Distance, Box::new(Rectangle::new(None, None)?), None, {
                Settings {
                    tolerance: -1.0,
                    ..Settings::default()
                }
            })
        };
        let fail = Solvers::new(Box::new(fail), 0);
        let error = session.solve(SolveInputs::default(), &fail).unwrap_err();
        assert_eq!(error.code, crate::protocol::ERROR_SOLVER_FAILED);
        assert!(error.message.starts_with("could not create the solver: "));
    }
}
