//! One connection's solver, created on its first `Run`, and the warm start carried from one `Run`
//! to the next.

use std::sync::{Mutex, MutexGuard, PoisonError};

use atrgen_runtime::{check_len, Optimizer, ProblemFunctions, SolverError};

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
pub(crate) struct Solvers<P: ProblemFunctions> {
    make: Box<MakeSolver<P>>,
    spare: Mutex<Vec<Optimizer<P>>>,
    max_spare: usize,
}

impl<P: ProblemFunctions> Solvers<P> {
    pub(crate) fn new(make: Box<MakeSolver<P>>, max_spare: usize) -> Self {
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

/// The solver of one connection and its warm-start state.
pub(crate) struct Session<P: ProblemFunctions> {
    solver: Option<Optimizer<P>>,
    /// Previous solution (zeros before the first solve): the default initial guess.
    warm_u: Vec<f64>,
    /// Previous multipliers, valid when `have_warm_y`.
    warm_y: Vec<f64>,
    have_warm_y: bool,
    /// Previous final penalty.
    warm_penalty: Option<f64>,
    /// Work vector handed to the solver, committed to `warm_u` only on success.
    work_u: Vec<f64>,
}

impl<P: ProblemFunctions> Session<P> {
    pub(crate) fn new() -> Self {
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
    pub(crate) fn reset(&mut self) {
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
            Some(&run.parameter),
            dims.n_p,
        )?;
        check_length(
            "initial_guess",
            ERROR_INITIAL_GUESS_LENGTH,
            run.initial_guess.as_deref(),
            dims.n_u,
        )?;
        check_length(
            "initial_lagrange_multipliers",
            ERROR_MULTIPLIERS_LENGTH,
            run.initial_lagrange_multipliers.as_deref(),
            dims.n_f1,
        )?;
        match &run.initial_guess {
            Some(u0) => self.work_u.copy_from_slice(u0),
            None => self.work_u.copy_from_slice(&self.warm_u),
        }
        let y0: Option<&[f64]> = match &run.initial_lagrange_multipliers {
            Some(y0) => Some(y0),
            None if self.have_warm_y => Some(&self.warm_y),
            None => None,
        };
        let c0 = run.initial_penalty.or(self.warm_penalty);
        let status = solver
            .solve(&run.parameter, &mut self.work_u, y0, c0)
            .map_err(|e| solver_failed(format!("solver failed: {e}")))?;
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
        write_success(out, &status, &self.work_u, multipliers)?;
        // Commit the warm start only after a successful solve.
        self.warm_u.copy_from_slice(&self.work_u);
        self.warm_y.copy_from_slice(multipliers);
        self.have_warm_y = true;
        self.warm_penalty = Some(status.penalty);
        Ok(())
    }
}
