//! The PANOC iteration on a smooth cost ψ over a set U.

use super::cache::PanocCache;
use crate::constraints::Constraint;
use crate::lbfgs::{all_finite, dot};
use crate::SolverError;
use std::time::Instant;

/// γ = GAMMA_L_COEFF / L: the step stays strictly inside (0, 1/L).
const GAMMA_L_COEFF: f64 = 0.95;
/// Relative and absolute finite-difference steps of the initial Lipschitz estimate.
const FD_REL: f64 = 1e-6;
const FD_ABS: f64 = 1e-8;
/// Floor of the Lipschitz estimate (a linear cost has L = 0).
const MIN_LIPSCHITZ: f64 = 1e-10;
/// Relative slack of the quadratic upper bound, so rounding does not trigger backtracking.
const LIPSCHITZ_SLACK: f64 = 1e-6;
/// At most this many doublings of L per iteration.
const MAX_LIPSCHITZ_BACKTRACKS: usize = 80;
/// At most this many halvings of τ before falling back to the safe step τ = 0.
const MAX_LINE_SEARCH: usize = 10;
/// A continued solve keeps this many of the previous solve's newest L-BFGS pairs. The older ones
/// describe ψ further from the new solution; keeping 2, 5, 10 or all 30 gave the same iterations
/// on the fleet's closed loop, and 2 or 5 the fewest instructions on case 2 (docs/BENCHMARKS.md).
const CONTINUED_PAIRS: usize = 5;
/// ... and only where the new start's ‖R‖∞ is within this many tolerances: where the problem
/// barely moved (robots waiting at an obstacle: one iteration instead of four). Where it moved
/// (sensor noise, a moving reference) the old pairs cost iterations: +9 % on case 3, +19 % of the
/// instructions on the case-2 replay, which 10 (or 100) tolerances avoid (docs/BENCHMARKS.md).
const CONTINUED_PAIRS_NEAR: f64 = 10.0;

/// A smooth cost ψ and its gradient.
pub(crate) trait Oracle {
    /// Writes ∇ψ(u) into `grad` and returns (ψ(u), f(u)), f being the plain cost.
    fn eval(&mut self, u: &[f64], grad: &mut [f64]) -> Result<(f64, f64), SolverError>;
    /// (ψ(u), f(u)) where the gradient is not needed: `Some` if the problem computes the value
    /// alone (cheaper), `None` if it cannot, and [`eval`](Self::eval) is to be used.
    fn value(&mut self, u: &[f64]) -> Result<Option<(f64, f64)>, SolverError>;
    /// Whether the oracle gives Newton-type directions ([`newton_direction`](Self::newton_direction))
    /// instead of PANOC's L-BFGS ones.
    fn has_newton_direction(&self) -> bool {
        false
    }
    /// Writes into `d` a direction for the trial step u − d at u (∇ψ(u) = `grad`, ū the
    /// forward-backward point for γ), or returns false when there is none at this point.
    fn newton_direction(
        &mut self,
        u: &[f64],
        grad: &[f64],
        u_bar: &[f64],
        gamma: f64,
        d: &mut [f64],
    ) -> Result<bool, SolverError> {
        let _ = (u, grad, u_bar, gamma, d);
        Ok(false)
    }
    /// After the line search of an iteration whose direction was asked for: whether it was
    /// the Newton-type one, and whether it was taken whole (τ = 1).
    fn newton_step_taken(&mut self, newton: bool, whole: bool) {
        let _ = (newton, whole);
    }
}

/// How an inner solve ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum InnerStatus {
    Converged,
    MaxIterations,
    OutOfTime,
}

/// Where an inner solve starts from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum InnerStart {
    /// A new ψ: evaluate it, estimate L, empty L-BFGS memory.
    Fresh,
    /// The previous inner solve converged on this same ψ (`last_evaluated`): carry on from where
    /// it stopped. `cache.psi` and `cache.grad` already hold ψ and ∇ψ at `cache.u`, and its L, γ
    /// and L-BFGS pairs (all valid for this ψ) are kept, as if one run had simply been given the
    /// tighter tolerance.
    Resume,
    /// The previous solve converged on a neighbouring ψ (the same problem at the next
    /// parameter, a warm-started MPC step): evaluate ψ, but keep that solve's L and γ, and, if
    /// the start is within [`CONTINUED_PAIRS_NEAR`] tolerances of stationarity, its newest
    /// [`CONTINUED_PAIRS`] pairs on probation: the first quasi-Newton step is tried at τ = 1
    /// only, and if the decrease fails the pairs are dropped and ū taken.
    Continue,
}

/// Result of an inner solve; the point itself is left in `cache.u`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct InnerOutcome {
    pub(crate) status: InnerStatus,
    pub(crate) iterations: usize,
    /// ‖R‖∞ at the returned point.
    pub(crate) fpr_norm: f64,
    /// f at the returned point.
    pub(crate) cost: f64,
    /// The returned point is the one the oracle evaluated last (so its by-products, such as
    /// the constraint values, are still current).
    pub(crate) last_evaluated: bool,
}

/// One PANOC iterate, as [`crate::Optimizer::solve_observed`] shows it to its observer: u_k,
/// the forward-backward point ū_k and the step γ_k = 0.95/L_k after the backtracking on L,
/// with the two halves of the stopping criterion the iteration computed there. It lets tests
/// check the iteration against the paper's formulas (the FBE's decrease, AKKT) from outside.
#[derive(Clone, Copy, Debug)]
pub struct PanocIterate<'a> {
    /// Index of the outer (penalty / ALM) iteration, from 0.
    pub outer_iteration: usize,
    /// Penalty parameter c of ψ in this outer iteration.
    pub penalty: f64,
    /// Index of the PANOC iteration within this inner solve, from 0.
    pub iteration: usize,
    /// The iterate u_k.
    pub u: &'a [f64],
    /// ū_k = Π_U(u_k − γ_k ∇ψ(u_k)).
    pub u_bar: &'a [f64],
    /// The step γ_k.
    pub gamma: f64,
    /// The Lipschitz estimate L_k.
    pub lipschitz: f64,
    /// ‖R_k‖∞, R_k = (u_k − ū_k)/γ_k.
    pub fpr_norm: f64,
    /// ‖R_k − ∇ψ(u_k) + ∇ψ(ū_k)‖∞; NaN where ∇ψ(ū_k) was not evaluated (the problem gives ψ's
    /// value alone, `ProblemFunctions::cost_constraints`, and ‖R_k‖∞ > tolerance decided).
    pub akkt: f64,
    /// ψ(u_k), the value the iteration uses (for tests that check ψ against its definition).
    pub psi: f64,
    /// ψ(ū_k).
    pub psi_bar: f64,
    /// The multipliers y of ψ in this outer iteration (len n_f1).
    pub multipliers: &'a [f64],
    /// Each F1 constraint's penalty c_k in ψ in this outer iteration (len n_f1): all equal to
    /// `penalty` unless per-constraint penalties apply (`Settings::exact_penalty` with box C, Y).
    pub constraint_penalties: &'a [f64],
}

/// Evaluates ψ and ∇ψ, turning NaN or infinity into an error.
fn eval_checked<O: Oracle>(
    oracle: &mut O,
    u: &[f64],
    grad: &mut [f64],
) -> Result<(f64, f64), SolverError> {
    let (psi, f) = oracle.eval(u, grad)?;
    if !psi.is_finite() || !f.is_finite() {
        return Err(SolverError::NotFiniteComputation { what: "cost" });
    }
    if !all_finite(grad) {
        return Err(SolverError::NotFiniteComputation { what: "gradient" });
    }
    Ok((psi, f))
}

/// ψ and f at u, with ∇ψ(u) in `grad` only where the oracle cannot give the value alone;
/// returns (ψ, f, whether `grad` was written).
fn value_checked<O: Oracle>(
    oracle: &mut O,
    u: &[f64],
    grad: &mut [f64],
) -> Result<(f64, f64, bool), SolverError> {
    match oracle.value(u)? {
        Some((psi, f)) if psi.is_finite() && f.is_finite() => Ok((psi, f, false)),
        Some(_) => Err(SolverError::NotFiniteComputation { what: "cost" }),
        None => eval_checked(oracle, u, grad).map(|(psi, f)| (psi, f, true)),
    }
}

/// ū = Π_U(u − γ g), R = (u − ū)/γ; returns ‖R‖².
fn forward_backward(
    u: &[f64],
    grad: &[f64],
    gamma: f64,
    u_set: &dyn Constraint,
    u_bar: &mut [f64],
    r: &mut [f64],
) -> Result<f64, SolverError> {
    for ((b, &ui), &gi) in u_bar.iter_mut().zip(u).zip(grad) {
        *b = ui - gamma * gi;
    }
    u_set.project(u_bar);
    let mut r_sq = 0.0;
    for ((ri, &ui), &bi) in r.iter_mut().zip(u).zip(u_bar.iter()) {
        *ri = (ui - bi) / gamma;
        r_sq += *ri * *ri;
    }
    if r_sq.is_finite() {
        Ok(r_sq)
    } else {
        Err(SolverError::ProjectionFailed { what: "U" })
    }
}

/// L ≈ ‖∇ψ(u + h) − ∇ψ(u)‖ / ‖h‖ with h_i = max(FD_REL |u_i|, FD_ABS).
fn estimate_lipschitz<O: Oracle>(
    oracle: &mut O,
    u: &[f64],
    grad: &[f64],
    u_h: &mut [f64],
    grad_h: &mut [f64],
) -> Result<f64, SolverError> {
    let mut h_sq = 0.0;
    for (uh, &ui) in u_h.iter_mut().zip(u) {
        *uh = ui + (FD_REL * ui.abs()).max(FD_ABS);
        // The step actually taken, after rounding.
        let h = *uh - ui;
        h_sq += h * h;
    }
    eval_checked(oracle, u_h, grad_h)?;
    let dg_sq: f64 = grad_h
        .iter()
        .zip(grad)
        .map(|(a, b)| (a - b) * (a - b))
        .sum();
    Ok((dg_sq / h_sq).sqrt().max(MIN_LIPSCHITZ))
}

/// Minimises ψ over U from `cache.u`, leaving the solution (a point of U) in `cache.u`.
///
/// Stops when max(‖R‖∞, AKKT) ≤ `tolerance`, the AKKT measure being
/// ‖R − ∇ψ(u) + ∇ψ(ū)‖∞, the residual of the optimality condition at ū. On reaching
/// `max_iterations` or `deadline`, it returns the best forward-backward point seen.
///
/// `start` says what of the previous call's state is reused ([`InnerStart`]).
///
/// `observe` sees every iterate once its step is fixed (a no-op closure in `solve`, compiled
/// away). Its `outer_iteration` and `penalty` are 0 and NaN here, `multipliers` and
/// `constraint_penalties` empty: the outer loop fills them in.
#[allow(clippy::too_many_arguments)] // the observer is the eighth; grouping them buys nothing
pub(crate) fn minimise<O: Oracle, F: FnMut(&PanocIterate<'_>)>(
    cache: &mut PanocCache,
    oracle: &mut O,
    u_set: &dyn Constraint,
    tolerance: f64,
    max_iterations: usize,
    deadline: Option<Instant>,
    start: InnerStart,
    observe: &mut F,
) -> Result<InnerOutcome, SolverError> {
    let c = cache;
    let mut psi = if start == InnerStart::Resume {
        c.psi
    } else {
        eval_checked(oracle, &c.u, &mut c.grad)?.0
    };
    let (mut lip, mut gamma) = match start {
        // The same ψ: carry on with the step and the curvature pairs of the previous solve.
        InnerStart::Resume => (c.lip, c.gamma),
        InnerStart::Continue => {
            c.lbfgs.keep_newest(CONTINUED_PAIRS);
            (c.lip, c.gamma)
        }
        InnerStart::Fresh => {
            c.lbfgs.reset();
            let lip = estimate_lipschitz(oracle, &c.u, &c.grad, &mut c.u_trial, &mut c.grad_trial)?;
            (lip, GAMMA_L_COEFF / lip)
        }
    };
    let mut r_sq = forward_backward(&c.u, &c.grad, gamma, u_set, &mut c.u_bar, &mut c.r)?;
    // Continued pairs describe ψ near the previous solution: kept only if the new start is
    // near stationarity too, and then given one chance (τ = 1) at the first step.
    if start == InnerStart::Continue
        && c.r
            .iter()
            .any(|ri| ri.abs() > CONTINUED_PAIRS_NEAR * tolerance)
    {
        c.lbfgs.reset();
    }
    // Newton-type directions where the oracle has one at the iterate, L-BFGS's elsewhere (its
    // pairs are kept up to date either way).
    let newton = oracle.has_newton_direction();
    let mut on_probation = start == InnerStart::Continue && !c.lbfgs.is_empty() && !newton;

    let mut best = (f64::INFINITY, f64::INFINITY, f64::NAN); // (criterion, ‖R‖∞, f)
    let mut k = 0;
    loop {
        // Backtrack on L until ψ(ū) ≤ ψ(u) − γ⟨∇ψ(u), R⟩ + (L γ²/2)‖R‖²: the quadratic upper
        // bound that makes γ = 0.95/L a valid step.
        // Only ψ(ū) is needed here; ∇ψ(ū) only for the AKKT test near convergence and when ū
        // becomes the next iterate. Where either is certain (‖R‖∞ within tolerance; no L-BFGS
        // pair to take a step with, and none this iteration can add), it is evaluated at once,
        // otherwise lazily, with ψ's value alone where the problem allows.
        let mut backtracks = 0;
        let (grad_dot_r, psi_bar, f_bar, have_grad_bar) = loop {
            let grad_dot_r = dot(&c.grad, &c.r);
            let near_convergence = c.r.iter().all(|ri| ri.abs() <= tolerance);
            let falls_back = !newton && c.lbfgs.is_empty() && (k == 0 || backtracks > 0);
            let evaluated = if near_convergence || falls_back {
                eval_checked(oracle, &c.u_bar, &mut c.grad_bar).map(|(psi, f)| (psi, f, true))
            } else {
                value_checked(oracle, &c.u_bar, &mut c.grad_bar)
            };
            match evaluated {
                Ok((psi_bar, f_bar, have_grad_bar)) => {
                    let bound = psi - gamma * grad_dot_r
                        + 0.5 * lip * gamma * gamma * r_sq
                        + LIPSCHITZ_SLACK * psi.abs();
                    if psi_bar <= bound || backtracks >= MAX_LIPSCHITZ_BACKTRACKS {
                        break (grad_dot_r, psi_bar, f_bar, have_grad_bar);
                    }
                }
                // A step too long for L overflowed the cost: a shorter one may not.
                Err(SolverError::NotFiniteComputation { .. })
                    if backtracks < MAX_LIPSCHITZ_BACKTRACKS => {}
                Err(e) => return Err(e),
            }
            backtracks += 1;
            lip *= 2.0;
            gamma *= 0.5;
            // The residual changes with γ, so the stored curvature pairs no longer apply.
            c.lbfgs.reset();
            r_sq = forward_backward(&c.u, &c.grad, gamma, u_set, &mut c.u_bar, &mut c.r)?;
        };

        let fpr_inf = c.r.iter().fold(0.0f64, |m, &ri| m.max(ri.abs()));
        debug_assert!(have_grad_bar || fpr_inf > tolerance);
        // AKKT is known where ∇ψ(ū) is; elsewhere ‖R‖∞ > tolerance already decides, and the
        // criterion (which picks the best point for an early exit) is ‖R‖∞ alone.
        let akkt = if have_grad_bar {
            c.r.iter()
                .zip(&c.grad)
                .zip(&c.grad_bar)
                .fold(0.0f64, |m, ((&ri, &gi), &gbi)| m.max((ri - gi + gbi).abs()))
        } else {
            f64::NAN
        };
        let criterion = if have_grad_bar {
            fpr_inf.max(akkt)
        } else {
            fpr_inf
        };
        observe(&PanocIterate {
            outer_iteration: 0,
            penalty: f64::NAN,
            iteration: k,
            u: &c.u,
            u_bar: &c.u_bar,
            gamma,
            lipschitz: lip,
            fpr_norm: fpr_inf,
            akkt,
            psi,
            psi_bar,
            multipliers: &[],
            constraint_penalties: &[],
        });
        if criterion < best.0 {
            best = (criterion, fpr_inf, f_bar);
            c.best_u.copy_from_slice(&c.u_bar);
        }
        if criterion <= tolerance {
            c.u.copy_from_slice(&c.u_bar);
            c.grad.copy_from_slice(&c.grad_bar);
            c.psi = psi_bar;
            c.lip = lip;
            c.gamma = gamma;
            return Ok(InnerOutcome {
                status: InnerStatus::Converged,
                iterations: k,
                fpr_norm: fpr_inf,
                cost: f_bar,
                // ū was evaluated by the backtracking loop just above.
                last_evaluated: true,
            });
        }
        let out_of_time = deadline.is_some_and(|d| Instant::now() >= d);
        if k >= max_iterations || out_of_time {
            c.u.copy_from_slice(&c.best_u);
            return Ok(InnerOutcome {
                status: if out_of_time {
                    InnerStatus::OutOfTime
                } else {
                    InnerStatus::MaxIterations
                },
                iterations: k,
                fpr_norm: best.1,
                cost: best.2,
                last_evaluated: false,
            });
        }

        // A pair is consistent only if both residuals used the same γ.
        if k > 0 && backtracks == 0 {
            c.lbfgs
                .update(&c.u, &c.u_prev, &c.r, &c.r_prev, r_sq.sqrt());
        }
        // Forward-backward envelope at u and the decrease the next point must achieve.
        let fbe = psi - gamma * grad_dot_r + 0.5 * gamma * r_sq;
        let sigma = (1.0 - gamma * lip) / (4.0 * gamma);
        let threshold = fbe - sigma * gamma * gamma * r_sq;
        c.u_prev.copy_from_slice(&c.u);
        c.r_prev.copy_from_slice(&c.r);

        // Line search u⁺ = u − (1 − τ)γR − τ d (d = H R by L-BFGS, or the Newton-type
        // direction), halving τ; τ = 0 gives u⁺ = ū, which always satisfies the decrease once
        // L is valid.
        let mut accepted = false;
        let newton_step =
            newton && oracle.newton_direction(&c.u, &c.grad, &c.u_bar, gamma, &mut c.d)?;
        let mut whole = false;
        let have_direction = if newton_step {
            true
        } else if c.lbfgs.is_empty() {
            false
        } else {
            c.d.copy_from_slice(&c.r);
            c.lbfgs.apply(&mut c.d);
            true
        };
        if have_direction {
            let mut tau = 1.0;
            let trials = if on_probation { 1 } else { MAX_LINE_SEARCH };
            for _ in 0..trials {
                let a = (1.0 - tau) * gamma;
                for (((t, &ui), &ri), &di) in c.u_trial.iter_mut().zip(&c.u).zip(&c.r).zip(&c.d) {
                    *t = ui - a * ri - tau * di;
                }
                match eval_checked(oracle, &c.u_trial, &mut c.grad_trial) {
                    Ok((psi_t, _)) => {
                        let rt_sq = forward_backward(
                            &c.u_trial,
                            &c.grad_trial,
                            gamma,
                            u_set,
                            &mut c.u_bar_trial,
                            &mut c.r_trial,
                        )?;
                        let fbe_t =
                            psi_t - gamma * dot(&c.grad_trial, &c.r_trial) + 0.5 * gamma * rt_sq;
                        if fbe_t <= threshold {
                            psi = psi_t;
                            r_sq = rt_sq;
                            accepted = true;
                            whole = tau == 1.0;
                            break;
                        }
                    }
                    // A blow-up along the quasi-Newton direction: step back towards ū.
                    Err(SolverError::NotFiniteComputation { .. }) => {}
                    Err(e) => return Err(e),
                }
                tau *= 0.5;
            }
        }
        if newton {
            oracle.newton_step_taken(newton_step, whole);
        }
        if on_probation && !accepted {
            c.lbfgs.reset();
        }
        on_probation = false;
        if !accepted {
            c.u_trial.copy_from_slice(&c.u_bar);
            if have_grad_bar {
                c.grad_trial.copy_from_slice(&c.grad_bar);
            } else {
                eval_checked(oracle, &c.u_bar, &mut c.grad_trial)?;
            }
            psi = psi_bar;
            r_sq = forward_backward(
                &c.u_trial,
                &c.grad_trial,
                gamma,
                u_set,
                &mut c.u_bar_trial,
                &mut c.r_trial,
            )?;
        }
        std::mem::swap(&mut c.u, &mut c.u_trial);
        std::mem::swap(&mut c.grad, &mut c.grad_trial);
        std::mem::swap(&mut c.u_bar, &mut c.u_bar_trial);
        std::mem::swap(&mut c.r, &mut c.r_trial);
        k += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::NoConstraints;

    /// ψ(u) = ½ Σ d_i (u_i − a_i)² with d = (1, 4), counting evaluations.
    struct Quadratic {
        a: [f64; 2],
        evaluations: usize,
    }

    impl Oracle for Quadratic {
        fn value(&mut self, _: &[f64]) -> Result<Option<(f64, f64)>, SolverError> {
            Ok(None)
        }
        fn eval(&mut self, u: &[f64], grad: &mut [f64]) -> Result<(f64, f64), SolverError> {
            self.evaluations += 1;
            let mut f = 0.0;
            for (i, d) in [1.0, 4.0].into_iter().enumerate() {
                grad[i] = d * (u[i] - self.a[i]);
                f += 0.5 * d * (u[i] - self.a[i]).powi(2);
            }
            Ok((f, f))
        }
    }

    /// Evaluations of one continued inner solve from near the minimiser (‖R‖∞ five tolerances,
    /// so continued pairs are kept), the cache holding L = 4 and, if `misleading`, one stored
    /// pair that claims a curvature 1000 times too small along the first axis; and the solution.
    fn continued_evaluations(misleading: bool) -> (usize, Vec<f64>) {
        let mut cache = PanocCache::new(2, 5);
        cache.u.copy_from_slice(&[0.3 + 5e-10, -0.2]);
        cache.lip = 4.0;
        cache.gamma = GAMMA_L_COEFF / 4.0;
        if misleading {
            assert!(cache
                .lbfgs
                .update(&[1e3, 0.0], &[0.0, 0.0], &[1.0, 0.0], &[0.0, 0.0], 1.0));
        }
        let mut psi = Quadratic {
            a: [0.3, -0.2],
            evaluations: 0,
        };
        let outcome = minimise(
            &mut cache,
            &mut psi,
            &NoConstraints::new(),
            1e-10,
            100,
            None,
            InnerStart::Continue,
            &mut |_| {},
        )
        .unwrap();
        assert_eq!(outcome.status, InnerStatus::Converged);
        (psi.evaluations, cache.u)
    }

    #[test]
    fn continued_pairs_that_fail_their_first_step_are_dropped_at_once() {
        let (clean, u_clean) = continued_evaluations(false);
        let (misled, u_misled) = continued_evaluations(true);
        for u in [&u_clean, &u_misled] {
            assert!(
                (u[0] - 0.3).abs() < 1e-9 && (u[1] + 0.2).abs() < 1e-9,
                "{u:?}"
            );
        }
        // The pair gets one trial step (one evaluation) and is then forgotten, so the rest of
        // the solve is the one without it. Halving τ along its direction, or keeping it for
        // the next iterations, costs ten or more.
        assert_eq!(
            misled,
            clean + 1,
            "with the misleading pair {misled}, without {clean}"
        );
    }
}
