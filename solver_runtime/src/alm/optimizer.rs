//! [`Optimizer`]: construction with validation, and the outer loop.

use super::augmented::{AlmCache, AugmentedCost};
use crate::constraints::Constraint;
use crate::panoc::cache::PanocCache;
use crate::panoc::engine::{minimise, InnerStart, InnerStatus, PanocIterate};
use crate::panoc::gauss_newton::GaussNewton;
use crate::{
    check_len, Dimensions, ExitStatus, ProblemFunctions, Settings, SolverError, SolverStatus,
    StageLayout,
};
use std::time::Instant;

/// The penalty stops growing here (a warm-start `c0` above it is kept): beyond it ψ is so
/// ill-conditioned that larger values only risk overflow.
const MAX_PENALTY: f64 = 1e12;

/// The sets of the augmented Lagrangian constraints `F1(u, p) ∈ C`.
pub struct AlmSets {
    /// C, convex, of dimension n_f1.
    pub c: Box<dyn Constraint>,
    /// Y, where the multipliers y are kept (a compact set containing the optimal multipliers,
    /// e.g. a large box), of dimension n_f1.
    pub y: Box<dyn Constraint>,
}

/// PANOC with a penalty / augmented Lagrangian outer loop, with all its memory.
///
/// The memory is allocated by [`Optimizer::new`]; [`Optimizer::solve`] allocates nothing.
pub struct Optimizer<P: ProblemFunctions> {
    problem: P,
    u_set: Box<dyn Constraint>,
    alm_sets: Option<AlmSets>,
    settings: Settings,
    dims: Dimensions,
    panoc: PanocCache,
    alm: AlmCache,
    /// The penalty at which the last solve converged in its first outer iteration (its step and
    /// curvature pairs are then still in `panoc`), for [`Optimizer::solve_continued`].
    continuable_at: Option<f64>,
    /// The Gauss–Newton direction's buffers when `Settings::gauss_newton`.
    gauss_newton: Option<GaussNewton>,
}

fn gauss_newton_unavailable(expected: &'static str) -> SolverError {
    SolverError::InvalidSettings {
        field: "gauss_newton",
        value: 1.0,
        expected,
    }
}

/// The problem's stage layout, checked against its dimensions and sets, for `Settings::gauss_newton`.
fn checked_stage_layout<P: ProblemFunctions>(
    problem: &P,
    dims: Dimensions,
    u_set: &dyn Constraint,
    alm_sets: Option<&AlmSets>,
) -> Result<StageLayout, SolverError> {
    let layout = problem.stage_layout().ok_or_else(|| {
        gauss_newton_unavailable(
            "false for a problem without a stage layout (ProblemFunctions::stage_layout)",
        )
    })?;
    if layout.nx == 0 || layout.nu == 0 || layout.stages * layout.nu != dims.n_u {
        return Err(gauss_newton_unavailable(
            "false, or a stage layout with nx, nu >= 1 and stages * nu = n_u",
        ));
    }
    if layout.f1_stages.len() != dims.n_f1
        || layout.f2_stages.len() != dims.n_f2
        || layout
            .f1_stages
            .iter()
            .chain(&layout.f2_stages)
            .any(|&k| k > layout.stages)
    {
        return Err(gauss_newton_unavailable(
            "false, or a stage layout with a stage in 0..=stages for every F1 and F2 row",
        ));
    }
    // The direction fixes the inputs the projection puts on a bound, and weighs each F1 row by
    // its own penalty term: both need boxes.
    if !u_set.is_separable() {
        return Err(gauss_newton_unavailable(
            "false unless U is a box (Rectangle, BallInf, NoConstraints)",
        ));
    }
    if alm_sets.is_some_and(|a| !(a.c.is_separable() && a.y.is_separable())) {
        return Err(gauss_newton_unavailable("false unless C and Y are boxes"));
    }
    Ok(layout)
}

fn check_set_dim(what: &'static str, set: &dyn Constraint, n: usize) -> Result<(), SolverError> {
    match set.dimension() {
        Some(d) => check_len(what, n, d),
        None => Ok(()),
    }
}

impl<P: ProblemFunctions> Optimizer<P> {
    /// Validates the settings and the sets against the problem's dimensions and allocates
    /// the cache. `alm_sets` must be given exactly when n_f1 > 0, with a convex C.
    pub fn new(
        problem: P,
        u_set: Box<dyn Constraint>,
        alm_sets: Option<AlmSets>,
        settings: Settings,
    ) -> Result<Self, SolverError> {
        settings.validate()?;
        let dims = problem.dimensions();
        if dims.n_u == 0 {
            return Err(SolverError::InvalidSettings {
                field: "n_u",
                value: 0.0,
                expected: "at least one decision variable",
            });
        }
        check_set_dim("U", u_set.as_ref(), dims.n_u)?;
        if u_set.parameter_len() > dims.n_p {
            return Err(SolverError::DimensionMismatch {
                what: "parameter (too short for what U reads from it)",
                expected: u_set.parameter_len(),
                got: dims.n_p,
            });
        }
        match (&alm_sets, dims.n_f1) {
            (None, 0) => {}
            (Some(_), 0) => {
                return Err(SolverError::InvalidSettings {
                    field: "alm_sets",
                    value: 0.0,
                    expected: "None when n_f1 = 0 (value is n_f1)",
                })
            }
            (None, n) => {
                return Err(SolverError::InvalidSettings {
                    field: "alm_sets",
                    value: n as f64,
                    expected: "Some(AlmSets { c, y }) when n_f1 > 0 (value is n_f1)",
                })
            }
            (Some(sets), n) => {
                check_set_dim("C", sets.c.as_ref(), n)?;
                check_set_dim("Y", sets.y.as_ref(), n)?;
                if !sets.c.is_convex() {
                    return Err(SolverError::InvalidSettings {
                        field: "alm_sets.c",
                        value: 0.0,
                        expected: "a convex set C (value is is_convex() as 0/1)",
                    });
                }
                if !(sets.y.is_convex() && sets.y.is_bounded()) {
                    return Err(SolverError::InvalidSettings {
                        field: "alm_sets.y",
                        value: 0.0,
                        expected: "a convex, bounded set Y for the multipliers",
                    });
                }
            }
        }
        let gauss_newton = if settings.gauss_newton {
            let layout = checked_stage_layout(&problem, dims, u_set.as_ref(), alm_sets.as_ref())?;
            Some(GaussNewton::new(layout))
        } else {
            None
        };
        Ok(Optimizer {
            gauss_newton,
            panoc: PanocCache::new(dims.n_u, settings.lbfgs_memory),
            alm: AlmCache::new(dims.n_f1, dims.n_f2),
            problem,
            u_set,
            alm_sets,
            settings,
            dims,
            continuable_at: None,
        })
    }

    /// Solves for parameter `p`, from the initial guess in `u` (overwritten by the solution,
    /// a point of U). `y0` (len n_f1, projected onto Y) and `c0` (> 0) warm-start the
    /// multipliers and the penalty; by default y = 0 and c = `initial_penalty`.
    ///
    /// Not converging is reported in the status; errors are wrong lengths, non-finite inputs
    /// or computations, and an invalid `c0`. Allocates nothing. The answer depends only on the
    /// arguments, never on earlier solves.
    pub fn solve(
        &mut self,
        p: &[f64],
        u: &mut [f64],
        y0: Option<&[f64]>,
        c0: Option<f64>,
    ) -> Result<SolverStatus, SolverError> {
        self.solve_from(p, u, y0, c0, false, |_| {})
    }

    /// [`solve`](Self::solve) for the next problem of a sequence, the next step of a
    /// warm-started MPC loop (`u`, `y0` the previous solution and multipliers): if the previous
    /// solve on this optimizer converged in its first outer iteration and this one starts at the
    /// same penalty, the first inner solve starts from that solve's step size γ instead of a new
    /// Lipschitz estimate, and, if its start is already near stationarity, from its newest L-BFGS
    /// pairs instead of an empty memory. Where consecutive problems barely differ (robots waiting
    /// at an obstacle) that is one PANOC iteration instead of 15; the pairs are dropped at once
    /// if their first step does not decrease the envelope.
    /// Otherwise it is `solve`. Unlike `solve`, the answer depends on the previous solve, as the
    /// warm start it continues does; the server uses it only within a connection, for a `Run`
    /// that gives no initial values.
    pub fn solve_continued(
        &mut self,
        p: &[f64],
        u: &mut [f64],
        y0: Option<&[f64]>,
        c0: Option<f64>,
    ) -> Result<SolverStatus, SolverError> {
        self.solve_from(p, u, y0, c0, true, |_| {})
    }

    /// [`solve`](Self::solve), showing every PANOC iterate to `observer` (for tests that check
    /// the iteration itself, e.g. the decrease of the forward-backward envelope). `solve` is
    /// this with a no-op observer, which the compiler removes.
    pub fn solve_observed<F: FnMut(&PanocIterate<'_>)>(
        &mut self,
        p: &[f64],
        u: &mut [f64],
        y0: Option<&[f64]>,
        c0: Option<f64>,
        observer: F,
    ) -> Result<SolverStatus, SolverError> {
        self.solve_from(p, u, y0, c0, false, observer)
    }

    /// [`solve_continued`](Self::solve_continued) with an observer, as `solve_observed`.
    pub fn solve_continued_observed<F: FnMut(&PanocIterate<'_>)>(
        &mut self,
        p: &[f64],
        u: &mut [f64],
        y0: Option<&[f64]>,
        c0: Option<f64>,
        observer: F,
    ) -> Result<SolverStatus, SolverError> {
        self.solve_from(p, u, y0, c0, true, observer)
    }

    fn solve_from<F: FnMut(&PanocIterate<'_>)>(
        &mut self,
        p: &[f64],
        u: &mut [f64],
        y0: Option<&[f64]>,
        c0: Option<f64>,
        continued: bool,
        mut observer: F,
    ) -> Result<SolverStatus, SolverError> {
        let start = Instant::now();
        // Whatever happens below, the state of an earlier solve is used at most once.
        let continuable_at = self.continuable_at.take();
        let dims = self.dims;
        check_len("parameter", dims.n_p, p.len())?;
        check_len("initial guess", dims.n_u, u.len())?;
        if !p.iter().all(|v| v.is_finite()) {
            return Err(SolverError::NotFiniteComputation { what: "parameter" });
        }
        if !u.iter().all(|v| v.is_finite()) {
            return Err(SolverError::NotFiniteComputation {
                what: "initial guess",
            });
        }
        if let Some(y0) = y0 {
            check_len("initial multipliers", dims.n_f1, y0.len())?;
            if !y0.iter().all(|v| v.is_finite()) {
                return Err(SolverError::NotFiniteComputation {
                    what: "initial multipliers",
                });
            }
        }
        let mut c = match c0 {
            Some(c0) if !(c0.is_finite() && c0 > 0.0) => {
                return Err(SolverError::InvalidSettings {
                    field: "initial penalty c0",
                    value: c0,
                    expected: "a finite number > 0",
                })
            }
            Some(c0) => c0,
            None => self.settings.initial_penalty,
        };

        // A set whose shape depends on p (the previous input of a rate-limited box) reads it
        // before anything is projected onto U.
        self.u_set.bind_parameter(p)?;

        let s = self.settings;
        let deadline = start.checked_add(s.max_duration);
        let continue_first = continued && continuable_at == Some(c);
        let Optimizer {
            problem,
            u_set,
            alm_sets,
            panoc,
            alm,
            continuable_at: continuable_next,
            gauss_newton,
            ..
        } = self;
        // Only a continued solve may start from an earlier solve's Gauss–Newton factorization.
        if let Some(gn) = gauss_newton.as_mut().filter(|_| !continue_first) {
            gn.forget();
        }
        let set_c = alm_sets.as_ref().map(|a| a.c.as_ref());
        let set_y = alm_sets.as_ref().map(|a| a.y.as_ref());
        let soft_y = set_y.filter(|_| s.exact_penalty);
        // With an exact penalty on a box C and a box Y, each constraint gets its own penalty,
        // raised only while its own residual stalls (as alpaqa does): a band out of reach at
        // one stage needs c·violation ≥ the penalty weight there, which must not stiffen ψ
        // for every other stage.
        let per_constraint =
            soft_y.is_some_and(|y| y.is_separable()) && set_c.is_some_and(|c| c.is_separable());
        alm.c1.fill(c);
        alm.prev_r1.fill(0.0);

        match y0 {
            Some(y0) => alm.y.copy_from_slice(y0),
            None => alm.y.fill(0.0),
        }
        if let Some(set_y) = set_y {
            set_y.project(&mut alm.y);
        }
        // Start from the initial guess's projection onto U: a guess far outside U (a huge
        // number, say) would otherwise be evaluated as given and could overflow the cost.
        panoc.u.copy_from_slice(u);
        u_set.project(&mut panoc.u);
        if !panoc.u.iter().all(|v| v.is_finite()) {
            return Err(SolverError::ProjectionFailed {
                what: "initial guess onto U",
            });
        }

        let mut tolerance = s.initial_tolerance;
        let (mut prev_f2, mut prev_dy) = (0.0, 0.0);
        let mut status = SolverStatus {
            exit_status: ExitStatus::NotConvergedIterations,
            num_outer_iterations: 0,
            num_inner_iterations: 0,
            last_problem_norm_fpr: f64::NAN,
            delta_y_norm_over_c: 0.0,
            f2_norm: 0.0,
            solve_time: start.elapsed(),
            penalty: c,
            cost: f64::NAN,
        };
        // The penalty of the previous inner solve if it converged (its state is then in the
        // cache); without F1 the next ψ is the same function when c is, so PANOC resumes.
        let mut converged_at: Option<f64> = None;
        for outer in 0..s.max_outer_iterations {
            let inner_start = if dims.n_f1 == 0 && converged_at == Some(c) {
                InnerStart::Resume
            } else if outer == 0 && continue_first {
                InnerStart::Continue
            } else {
                InnerStart::Fresh
            };
            if !per_constraint {
                alm.c1.fill(c);
            }
            let mut cost = AugmentedCost {
                problem: &mut *problem,
                p,
                set_c,
                soft_y,
                c,
                c1: per_constraint.then_some(&alm.c1[..]),
                c1_all: &alm.c1,
                f1: &mut alm.f1,
                w1: &mut alm.w1,
                y: &alm.y,
                f2: &mut alm.f2,
                last_terms: (0.0, 0.0),
                gauss_newton: gauss_newton.as_mut(),
            };
            let inner = minimise(
                panoc,
                &mut cost,
                u_set.as_ref(),
                tolerance,
                s.max_inner_iterations,
                deadline,
                inner_start,
                &mut |it: &PanocIterate<'_>| {
                    observer(&PanocIterate {
                        outer_iteration: outer,
                        penalty: c,
                        multipliers: &alm.y,
                        constraint_penalties: &alm.c1,
                        ..*it
                    })
                },
            )?;
            converged_at = inner.last_evaluated.then_some(c);
            // Constraint values at the inner solution; w1 becomes y + c(F1 − Π_C(F1 + y/c)).
            // When the solution was the last point evaluated, w1 and c·F2 are already there.
            let (_, f2_sq) = if inner.last_evaluated {
                cost.last_terms
            } else {
                cost.penalty_terms(&panoc.u)?
            };
            let f2_norm = f2_sq.sqrt();
            // ‖Δy‖ is measured before Π_Y: ‖w1 − y‖/c = ‖F1 − Π_C(F1 + y/c)‖, the violation
            // of F1 ∈ C and of complementarity. (After Π_Y it would vanish whenever Y clips y,
            // and report convergence at an infeasible point.) With an exact penalty w1 is
            // already in Y and this is the residual of the soft problem's F1 − z ∈ C.
            let mut dy_sq = 0.0;
            for (y, &w) in alm.y.iter().zip(alm.w1.iter()) {
                dy_sq += (w - *y) * (w - *y);
            }
            // Per-constraint penalties: ‖Δy‖/c is replaced by the norm of the residuals
            // r_k = Δy_k/c_k (kept in f1, free after the inner solve); each constraint is
            // judged alone, so the measure is the largest |r_k|.
            let mut r1_max: f64 = 0.0;
            if per_constraint {
                for (k, (&y, &w)) in alm.y.iter().zip(alm.w1.iter()).enumerate() {
                    let r = ((w - y) / alm.c1[k]).abs();
                    r1_max = r1_max.max(r);
                    alm.f1[k] = r;
                }
            }
            if let Some(set_y) = set_y {
                set_y.project(&mut alm.w1);
                if !alm.w1.iter().all(|v| v.is_finite()) {
                    return Err(SolverError::ProjectionFailed { what: "Y" });
                }
                alm.y.copy_from_slice(&alm.w1);
            }
            let dy_norm = dy_sq.sqrt();
            let dy_over_c = if per_constraint { r1_max } else { dy_norm / c };

            status.num_outer_iterations = outer + 1;
            status.num_inner_iterations += inner.iterations;
            status.last_problem_norm_fpr = inner.fpr_norm;
            status.delta_y_norm_over_c = dy_over_c;
            status.f2_norm = f2_norm;
            status.penalty = if per_constraint {
                alm.c1.iter().fold(c, |m, &ck| m.max(ck))
            } else {
                c
            };
            status.cost = inner.cost;

            let at_final_tolerance = tolerance <= s.tolerance;
            if inner.status == InnerStatus::Converged
                && at_final_tolerance
                && dy_over_c <= s.delta_tolerance
                && f2_norm <= s.delta_tolerance
            {
                status.exit_status = ExitStatus::Converged;
                if outer == 0 {
                    *continuable_next = Some(c);
                }
                break;
            }
            if inner.status == InnerStatus::OutOfTime
                || deadline.is_some_and(|d| Instant::now() >= d)
            {
                status.exit_status = ExitStatus::NotConvergedOutOfTime;
                break;
            }
            // Raise the penalty when a violation still above tolerance did not shrink by the
            // sufficient-decrease factor (on the first iteration: whenever it is above tolerance).
            let theta = s.sufficient_decrease_coefficient;
            if per_constraint && outer + 1 < s.max_outer_iterations {
                // Each c_k grows when its own residual did not shrink enough.
                let tol_k = s.delta_tolerance;
                for ((ck, prev), &r) in alm
                    .c1
                    .iter_mut()
                    .zip(alm.prev_r1.iter_mut())
                    .zip(alm.f1.iter())
                {
                    if r > tol_k && r > theta * *prev {
                        *ck = (*ck * s.penalty_update_factor).min(MAX_PENALTY.max(*ck));
                    }
                    *prev = r;
                }
            }
            let f2_stalled = f2_norm > s.delta_tolerance && f2_norm > theta * prev_f2;
            let y_stalled =
                !per_constraint && dy_norm / c > s.delta_tolerance && dy_norm > theta * prev_dy;
            if (f2_stalled || y_stalled) && outer + 1 < s.max_outer_iterations {
                c = (c * s.penalty_update_factor).min(MAX_PENALTY.max(c));
            }
            prev_f2 = f2_norm;
            prev_dy = dy_norm;
            // Snap to the final tolerance when within rounding of it (1e-4 · 0.1⁴ ≠ 1e-8).
            tolerance *= s.tolerance_update_factor;
            if tolerance <= s.tolerance * (1.0 + 1e-9) {
                tolerance = s.tolerance;
            }
        }
        u.copy_from_slice(&panoc.u);
        status.solve_time = start.elapsed();
        Ok(status)
    }

    /// The multipliers y after the last solve (len n_f1).
    pub fn multipliers(&self) -> &[f64] {
        &self.alm.y
    }

    /// Size of the cache in `f64`s: (13 + 2m)·n_u + 2m + 5·n_f1 + n_f2, m the L-BFGS memory;
    /// with `Settings::gauss_newton` also the stage model, its factorization and the rows'
    /// weights, O(N (nx² + nu² + nx·nu) + (n_f1 + n_f2)(nx + nu)).
    pub fn cache_size_floats(&self) -> usize {
        self.panoc.floats()
            + self.alm.floats()
            + self.gauss_newton.as_ref().map_or(0, |g| g.floats())
    }

    /// The problem's dimensions.
    pub fn dimensions(&self) -> Dimensions {
        self.dims
    }

    /// The settings in use.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The problem, e.g. to inspect it after a solve.
    pub fn problem(&self) -> &P {
        &self.problem
    }
}
