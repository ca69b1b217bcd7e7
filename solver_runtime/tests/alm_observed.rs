//! The outer loop seen through `Optimizer::solve_observed`: ψ's value at every reported point
//! against its definition, and the penalty schedules (shared c and per-constraint c_k) against
//! the documented rules, replayed here from the reported inner solutions.
//!
//! The problems are projections, f = ½‖u − z‖², F1 = u, C a box, so the test evaluates f, F1,
//! Π_C and Π_Y itself (clamping) and knows each constraint's behaviour in closed form: for an
//! active upper bound b with y* = z − b, the inner solution is u = (z + cb − y)/(1 + c), so
//! the residual is r = |y* − y|/(1 + c) and the error in y shrinks by 1/(1 + c) per outer
//! iteration — c grows only while 1/(1 + c) > θ.

mod common;

use atrgen_runtime::constraints::{BallInf, NoConstraints, Rectangle};
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, PanocIterate, Settings, SolverStatus};
use common::{identity_f1, projection_cost, Fns};
use std::time::Duration;

/// ψ is compared to its definition to this relative accuracy (the runtime sums in another
/// order, so a few ulps apart).
const PSI_RTOL: f64 = 1e-12;

/// One reported iterate, copied out.
#[derive(Clone, Debug)]
struct Seen {
    outer: usize,
    c: f64,
    u: Vec<f64>,
    u_bar: Vec<f64>,
    psi: f64,
    psi_bar: f64,
    y: Vec<f64>,
    ck: Vec<f64>,
    criterion: f64,
}

fn observed<P: atrgen_runtime::ProblemFunctions>(
    opt: &mut Optimizer<P>,
    p: &[f64],
    u: &mut [f64],
    y0: Option<&[f64]>,
) -> (SolverStatus, Vec<Seen>) {
    let mut seen = Vec::new();
    let st = opt
        .solve_observed(p, u, y0, None, |it: &PanocIterate<'_>| {
            seen.push(Seen {
                outer: it.outer_iteration,
                c: it.penalty,
                u: it.u.to_vec(),
                u_bar: it.u_bar.to_vec(),
                psi: it.psi,
                psi_bar: it.psi_bar,
                y: it.multipliers.to_vec(),
                ck: it.constraint_penalties.to_vec(),
                criterion: it.fpr_norm.max(it.akkt),
            })
        })
        .unwrap();
    (st, seen)
}

/// The last iterate of each outer iteration: its ū is that inner problem's solution.
fn last_of_each_outer(seen: &[Seen]) -> Vec<&Seen> {
    (0..seen.len())
        .filter(|&j| seen.get(j + 1).map_or(true, |n| n.outer != seen[j].outer))
        .map(|j| &seen[j])
        .collect()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= PSI_RTOL * (1.0 + b.abs())
}

fn projection_value(u: &[f64], z: &[f64]) -> f64 {
    u.iter().zip(z).map(|(a, b)| 0.5 * (a - b).powi(2)).sum()
}

fn no_deadline() -> Duration {
    Duration::from_secs(3600)
}

/// Penalty only: ψ(u) = f(u) + (c/2)‖F2(u)‖² at every reported u and ū, with the reported c.
/// min ½‖u − z‖² s.t. u0 + u1 − 1 = 0, z = (2, 1): u* = (1, 0).
#[test]
fn penalty_psi_is_the_cost_plus_half_c_times_the_squared_violation() {
    fn cost(u: &[f64], p: &[f64], _: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
        g[0] = u[0] - p[0] + w2[0];
        g[1] = u[1] - p[1] + w2[0];
        projection_value(u, p)
    }
    fn cons(u: &[f64], _: &[f64], _: &mut [f64], f2: &mut [f64]) {
        f2[0] = u[0] + u[1] - 1.0;
    }
    let z = [2.0, 1.0];
    let psi = |u: &[f64], c: f64| projection_value(u, &z) + 0.5 * c * (u[0] + u[1] - 1.0).powi(2);
    let s = Settings {
        max_duration: no_deadline(),
        tolerance: 1e-8,
        delta_tolerance: 1e-3,
        max_outer_iterations: 40,
        penalty_update_factor: 10.0,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(2, 2, 0, 1, cost, cons),
        Box::new(NoConstraints::new()),
        None,
        s,
    )
    .unwrap();
    let mut u = [0.0; 2];
    let (st, seen) = observed(&mut opt, &z, &mut u, None);
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    for it in &seen {
        assert!(it.y.is_empty() && it.ck.is_empty());
        let (e, e_bar) = (psi(&it.u, it.c), psi(&it.u_bar, it.c));
        assert!(
            close(it.psi, e),
            "outer {}: ψ(u) {} ≠ {e}",
            it.outer,
            it.psi
        );
        assert!(close(it.psi_bar, e_bar), "ψ(ū) {} ≠ {e_bar}", it.psi_bar);
    }
    // ψ must differ from f somewhere, or the check would not see the penalty term.
    assert!(seen
        .iter()
        .any(|it| (it.psi - projection_value(&it.u, &z)).abs() > 1e-3));
    // The quadratic penalty's solution is off by |F2| ≤ 1e-3 along (1, 1)/2.
    assert!((u[0] - 1.0).abs() < 1e-3 && u[1].abs() < 1e-3, "{u:?}");
}

/// Augmented Lagrangian, one shared c: ψ(u) = f(u) + (c/2) dist²_C(F1(u) + y/c) with the
/// reported y and c, at every reported point. The penalty rule, replayed from the inner
/// solutions: c ← c·β exactly when ‖Δy‖/c > δ and ‖Δy‖ > θ‖Δy_prev‖, Δy = c(F1 − Π_C(F1 + y/c))
/// before Π_Y. The initial c is below 1, where ‖Δy‖/c and ‖Δy‖·c are different tests.
#[test]
fn alm_psi_and_the_shared_penalty_rule_match_their_definitions() {
    // C = [−1, 1]²: component 0 active (z = 3, y* = 2), component 1 inactive.
    let z = [3.0, 0.5];
    let (lo, hi) = ([-1.0, -1.0], [1.0, 1.0]);
    let (delta, theta, beta) = (1e-3, 0.1, 3.0);
    let s = Settings {
        max_duration: no_deadline(),
        initial_penalty: 0.01,
        initial_tolerance: 1e-9,
        tolerance: 1e-9,
        delta_tolerance: delta,
        penalty_update_factor: beta,
        sufficient_decrease_coefficient: theta,
        max_outer_iterations: 40,
        ..Settings::default()
    };
    let sets = AlmSets {
        c: Box::new(Rectangle::new(Some(lo.to_vec()), Some(hi.to_vec())).unwrap()),
        y: Box::new(BallInf::new(None, 100.0).unwrap()),
    };
    let mut opt = Optimizer::new(
        Fns::new(2, 2, 2, 0, projection_cost, identity_f1),
        Box::new(NoConstraints::new()),
        Some(sets),
        s,
    )
    .unwrap();
    let mut u = [0.0; 2];
    // y0 close to y* = (2, 0): the first residual is small, so only the c-scaling decides.
    let y0 = [1.95, 0.0];
    let (st, seen) = observed(&mut opt, &z, &mut u, Some(&y0));
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    // Δy/c-part of each constraint: s = t − Π_C t, t = F1 + y/c.
    let residual = |u: &[f64], y: &[f64], c: f64| -> Vec<f64> {
        (0..2)
            .map(|k| {
                let t = u[k] + y[k] / c;
                t - t.clamp(lo[k], hi[k])
            })
            .collect()
    };
    for it in &seen {
        assert!(
            it.ck.iter().all(|&ck| ck == it.c),
            "{:?} vs {}",
            it.ck,
            it.c
        );
        for (pt, value) in [(&it.u, it.psi), (&it.u_bar, it.psi_bar)] {
            let d = residual(pt, &it.y, it.c);
            let e = projection_value(pt, &z) + 0.5 * it.c * (d[0] * d[0] + d[1] * d[1]);
            assert!(close(value, e), "outer {}: ψ {value} ≠ {e}", it.outer);
        }
    }
    let ends = last_of_each_outer(&seen);
    let (mut prev_dy, mut decided_by_scaling) = (0.0, 0);
    assert_eq!(ends[0].y, y0);
    for (j, it) in ends.iter().enumerate() {
        assert!(it.criterion <= 1e-9, "outer {j} converged");
        // Δy = c s − y, taken before Π_Y.
        let d = residual(&it.u_bar, &it.y, it.c);
        let dy = (0..2)
            .map(|k| (it.c * d[k] - it.y[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        if let Some(next) = ends.get(j + 1) {
            let y_next: Vec<f64> = (0..2).map(|k| (it.c * d[k]).clamp(-100.0, 100.0)).collect();
            for (got, want) in next.y.iter().zip(&y_next) {
                assert!(
                    (got - want).abs() <= 1e-12 * (1.0 + want.abs()),
                    "y after {j}"
                );
            }
            assert!(
                ((dy / it.c) - delta).abs() > 1e-6 * delta,
                "tie at outer {j}"
            );
            let stalled = dy / it.c > delta && dy > theta * prev_dy;
            let expected = if stalled { it.c * beta } else { it.c };
            assert_eq!(
                next.c, expected,
                "outer {j}: ‖Δy‖ = {dy}, previous {prev_dy}"
            );
            if stalled != (dy * it.c > delta && dy > theta * prev_dy) {
                decided_by_scaling += 1;
            }
        }
        prev_dy = dy;
    }
    assert!(
        decided_by_scaling > 0,
        "the test must reach the ‖Δy‖/c case"
    );
    // Stopped at r ≤ δ: u0 − 1 = r and y* − y = r in closed form (plus the inner tolerance).
    let bound = delta + 1e-8;
    assert!(
        (u[0] - 1.0).abs() <= bound && (u[1] - 0.5).abs() < 1e-8,
        "{u:?}"
    );
    let y = opt.multipliers();
    assert!((y[0] - 2.0).abs() <= bound && y[1] == 0.0, "{y:?}");
}

/// Exact penalty on a box band with per-constraint penalties c_k (box C and Y, `exact_penalty`).
/// ψ(u) = f(u) + Σ_k H_k(s_k), s_k = t_k − Π_C t_k, t_k = F1_k + y_k/c_k, H_k the Huber function
/// c_k s²/2 for |c_k s| ≤ ρ, ρ|s| − ρ²/(2c_k) beyond (the Moreau envelope of ρ|·|). The rule,
/// replayed: with r_k = |Π_Y(c_k s_k) − y_k|/c_k at the inner solution, c_k ← c_k·β exactly
/// when r_k > δ and r_k > θ r_k,prev (r_k,prev = 0 at first); y_k ← Π_Y(c_k s_k). Constraints:
/// 0 active with a multiplier inside Y, whose c_k grows until 1/(1 + c_k) ≤ θ; 1 inactive;
/// 2 started within δ of its multiplier (r ≤ δ: never raised); 3 with a first residual between δ
/// and θ (raised: the previous residual is 0), raised until r ≤ δ; 4 whose multiplier z − b = 19 lies outside
/// Y = [−ρ, ρ], ρ = 10 (solution z − ρ).
#[test]
fn exact_penalty_psi_and_the_per_constraint_penalty_rule_match_their_definitions() {
    const N: usize = 5;
    let z = [3.0, 0.2, 1.5, 1.1, 20.0];
    let (lo, hi) = ([-1.0; N], [1.0; N]);
    let rho = 10.0;
    let (delta, theta, beta) = (1e-3, 0.1, 1.75);
    // y* − y0: 2, 0, 1e-3 (r = 5e-4 with c = 1), 0.1 (r = 0.05), 19.
    let y0 = [0.0, 0.0, 0.5 - 1e-3, 0.0, 0.0];
    let s = Settings {
        max_duration: no_deadline(),
        initial_tolerance: 1e-10,
        tolerance: 1e-10,
        delta_tolerance: delta,
        penalty_update_factor: beta,
        sufficient_decrease_coefficient: theta,
        max_outer_iterations: 40,
        exact_penalty: true,
        ..Settings::default()
    };
    let sets = AlmSets {
        c: Box::new(Rectangle::new(Some(lo.to_vec()), Some(hi.to_vec())).unwrap()),
        y: Box::new(BallInf::new(None, rho).unwrap()),
    };
    let mut opt = Optimizer::new(
        Fns::new(N, N, N, 0, projection_cost, identity_f1),
        Box::new(NoConstraints::new()),
        Some(sets),
        s,
    )
    .unwrap();
    let mut u = [0.0; N];
    let (st, seen) = observed(&mut opt, &z, &mut u, Some(&y0));
    assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    let gap = |pt: &[f64], y: &[f64], ck: &[f64], k: usize| {
        let t = pt[k] + y[k] / ck[k];
        t - t.clamp(lo[k], hi[k])
    };
    let huber = |sk: f64, ck: f64| {
        if (ck * sk).abs() <= rho {
            0.5 * ck * sk * sk
        } else {
            rho * sk.abs() - rho * rho / (2.0 * ck)
        }
    };
    let mut saw_beyond = false;
    for it in &seen {
        assert_eq!(it.c, 1.0, "no F2: the shared c stays");
        for (pt, value) in [(&it.u, it.psi), (&it.u_bar, it.psi_bar)] {
            let mut e = projection_value(pt, &z);
            for k in 0..N {
                let sk = gap(pt, &it.y, &it.ck, k);
                saw_beyond |= (it.ck[k] * sk).abs() > rho;
                e += huber(sk, it.ck[k]);
            }
            assert!(close(value, e), "outer {}: ψ {value} ≠ {e}", it.outer);
        }
    }
    assert!(saw_beyond, "the envelope's linear part must be reached");
    let ends = last_of_each_outer(&seen);
    assert_eq!(ends[0].ck, vec![1.0; N]);
    let mut prev_r = [0.0; N];
    let mut raised = [0usize; N];
    let mut kept_above_delta = 0;
    for (j, it) in ends.iter().enumerate() {
        assert!(it.criterion <= 1e-10, "outer {j} converged");
        let Some(next) = ends.get(j + 1) else { break };
        for k in 0..N {
            let w = (it.ck[k] * gap(&it.u_bar, &it.y, &it.ck, k)).clamp(-rho, rho);
            let r = (w - it.y[k]).abs() / it.ck[k];
            assert!(
                (next.y[k] - w).abs() <= 1e-12 * (1.0 + w.abs()),
                "y_{k} at {j}"
            );
            if r > 0.0 {
                assert!((r - delta).abs() > 1e-6 * delta, "tie with δ: {k} at {j}");
                assert!((r - theta * prev_r[k]).abs() > 1e-9 * r, "tie: {k} at {j}");
            }
            let raise = r > delta && r > theta * prev_r[k];
            let expected = if raise { it.ck[k] * beta } else { it.ck[k] };
            assert_eq!(next.ck[k], expected, "c_{k} after outer {j}: r = {r}");
            raised[k] += usize::from(raise);
            kept_above_delta += usize::from(!raise && r > delta);
            prev_r[k] = r;
        }
    }
    // What the closed form predicts: constraint 0's c_k goes 1, 1.75, 3.06, 5.36, 9.38 (r = 1,
    // 0.36, 0.09, 0.014, then 1/(1 + c) < θ), 1 and 2 never, 3 three times (r = 0.05, 0.018,
    // 0.0045, then 7.0e-4 ≤ δ).
    assert_eq!(
        (raised[0], raised[1], raised[2], raised[3]),
        (4, 0, 0, 3),
        "{raised:?}"
    );
    assert!(raised[4] > 0, "{raised:?}");
    assert!(
        kept_above_delta > 0,
        "a residual above δ that shrank enough"
    );
    let last = ends.last().unwrap();
    assert_eq!(st.penalty, last.ck.iter().fold(1.0, |m: f64, &c| m.max(c)));
    // Stopped at every r_k ≤ δ: for the ones held at b, u_k − b = r_k and y*_k − y_k = r_k in
    // closed form (plus the inner tolerance); the saturated one sits at z − ρ with y = ρ.
    let bound = delta + 1e-8;
    let expected_u = [1.0, 0.2, 1.0, 1.0, 10.0];
    let y_star = [2.0, 0.0, 0.5, 0.1, 10.0];
    let y = opt.multipliers();
    for k in 0..N {
        assert!((u[k] - expected_u[k]).abs() <= bound, "{u:?}");
        assert!((y[k] - y_star[k]).abs() <= bound, "{y:?}");
    }
}

/// The fused evaluation (`augmented_cost_gradient`) with F1 and F2 together: min ½‖u − z‖² s.t.
/// u ∈ C = [−1, 1]² (F1 = u) and u0 − u1 − 0.5 = 0 (F2, penalty), z = (3, −0.2). ψ(u) =
/// f(u) + Σ_k H_k(s_k) + (c/2) F2(u)², H_k = (c_k/2)s_k² without the exact penalty, the Huber
/// function with it, checked at every reported point; the solution is u* = (1, 0.5).
#[test]
fn fused_evaluation_psi_has_the_f1_and_the_f2_terms() {
    const Z: [f64; 2] = [3.0, -0.2];
    const RHO: f64 = 100.0;
    struct FusedBand;
    impl atrgen_runtime::ProblemFunctions for FusedBand {
        fn dimensions(&self) -> atrgen_runtime::Dimensions {
            atrgen_runtime::Dimensions {
                n_u: 2,
                n_p: 0,
                n_f1: 2,
                n_f2: 1,
            }
        }
        fn constraints(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
            _: &mut [f64],
        ) -> Result<(), atrgen_runtime::SolverError> {
            panic!("the fused evaluation is provided")
        }
        fn cost_gradient(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
        ) -> Result<f64, atrgen_runtime::SolverError> {
            panic!("the fused evaluation is provided")
        }
        fn augmented_cost_gradient(
            &mut self,
            u: &[f64],
            _: &[f64],
            weights: atrgen_runtime::AugmentedWeights<'_>,
            f1: &mut [f64],
            f2: &mut [f64],
            g: &mut [f64],
        ) -> Result<Option<f64>, atrgen_runtime::SolverError> {
            f1.copy_from_slice(u);
            f2[0] = u[0] - u[1] - 0.5;
            let w2 = weights.c2 * f2[0];
            for k in 0..2 {
                let t = u[k] + weights.y[k] / weights.c1[k];
                let mut w = weights.c1[k] * (t - t.clamp(-1.0, 1.0));
                if weights.soft {
                    w = w.clamp(-RHO, RHO);
                }
                let sign = if k == 0 { 1.0 } else { -1.0 };
                g[k] = u[k] - Z[k] + w + sign * w2;
            }
            Ok(Some(projection_value(u, &Z)))
        }
    }
    for exact_penalty in [false, true] {
        let s = Settings {
            max_duration: no_deadline(),
            tolerance: 1e-9,
            delta_tolerance: 1e-4,
            max_outer_iterations: 40,
            penalty_update_factor: 5.0,
            exact_penalty,
            ..Settings::default()
        };
        let sets = AlmSets {
            c: Box::new(Rectangle::new(Some(vec![-1.0; 2]), Some(vec![1.0; 2])).unwrap()),
            y: Box::new(BallInf::new(None, RHO).unwrap()),
        };
        let mut opt =
            Optimizer::new(FusedBand, Box::new(NoConstraints::new()), Some(sets), s).unwrap();
        let mut u = [0.0; 2];
        let (st, seen) = observed(&mut opt, &[], &mut u, None);
        assert_eq!(
            st.exit_status,
            ExitStatus::Converged,
            "{exact_penalty}: {st:?}"
        );
        let mut f2_seen: f64 = 0.0;
        for it in &seen {
            for (pt, value) in [(&it.u, it.psi), (&it.u_bar, it.psi_bar)] {
                let f2 = pt[0] - pt[1] - 0.5;
                f2_seen = f2_seen.max(f2.abs());
                let mut e = projection_value(pt, &Z) + 0.5 * it.c * f2 * f2;
                for ((&x, &y), &ck) in pt.iter().zip(&it.y).zip(&it.ck) {
                    let t = x + y / ck;
                    let sk = t - t.clamp(-1.0, 1.0);
                    e += if !exact_penalty || (ck * sk).abs() <= RHO {
                        0.5 * ck * sk * sk
                    } else {
                        RHO * sk.abs() - RHO * RHO / (2.0 * ck)
                    };
                }
                assert!(
                    close(value, e),
                    "{exact_penalty}, outer {}: ψ {value} ≠ {e}",
                    it.outer
                );
            }
        }
        assert!(f2_seen > 0.1, "the F2 term must take part");
        // |F2| ≤ 1e-4 and the F1 residual ≤ 1e-4 at the end bound the error on u.
        assert!(
            (u[0] - 1.0).abs() < 1e-3 && (u[1] - 0.5).abs() < 1e-3,
            "{u:?}"
        );
    }
}
