//! `Optimizer::solve_continued`: the next solve of a warm-started sequence starts from the previous
//! solve's step size and newest curvature pairs, when that solve converged in one outer iteration at
//! the same penalty, and is an ordinary `solve` otherwise. It must reach the solutions `solve` reaches
//! (the stopping test is the same), take fewer evaluations on slowly changing problems, and use an
//! earlier solve's state at most once and never across a different start.

mod common;

use atrgen_runtime::constraints::Rectangle;
use atrgen_runtime::{ExitStatus, Optimizer, Settings, SolverStatus};
use common::ROLLOUT_STAGES as N;
use common::{max_abs_diff, projection_onto_a_box, rollout, rollout_adjoint, Fns};

/// Tracking p[0] with the rollout of tests/common (x_{k+1} = x_k + 0.1 sin u_k): nonquadratic,
/// inputs in [-1, 1], so consecutive targets are a small MPC-like sequence.
fn tracking_cost(u: &[f64], p: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let mut x = [0.0; N + 1];
    let f = rollout(u, p, &mut x);
    rollout_adjoint(u, p, &x, &[0.0; N], g);
    f
}

fn tracking() -> Optimizer<Fns> {
    let u_set = Rectangle::new(Some(vec![-1.0; N]), Some(vec![1.0; N])).unwrap();
    let s = Settings {
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        ..Settings::default()
    };
    Optimizer::new(
        Fns::unconstrained(N, 1, tracking_cost),
        Box::new(u_set),
        None,
        s,
    )
    .unwrap()
}

/// Targets that drift, stand still (as robots waiting), jump, and drift again.
fn targets() -> Vec<f64> {
    let mut t: Vec<f64> = (0..15).map(|k| 0.5 + 0.004 * k as f64).collect();
    t.extend((0..15).map(|k| 0.56 + 1e-9 * (k % 3) as f64));
    t.extend((0..10).map(|k| 0.40 - 0.003 * k as f64));
    t
}

/// Solves the sequence warm (each from the previous solution), continued or not.
fn chain(continued: bool) -> (Vec<[f64; N]>, Vec<SolverStatus>, usize) {
    let mut opt = tracking();
    let mut u = [0.0; N];
    let (mut solutions, mut statuses) = (Vec::new(), Vec::new());
    for (k, &t) in targets().iter().enumerate() {
        let st = if continued && k > 0 {
            opt.solve_continued(&[t], &mut u, None, None)
        } else {
            opt.solve(&[t], &mut u, None, None)
        }
        .unwrap();
        solutions.push(u);
        statuses.push(st);
    }
    (solutions, statuses, opt.problem().evaluations)
}

#[test]
fn continued_solves_reach_the_plain_solutions_with_fewer_evaluations() {
    let (plain, plain_status, plain_evaluations) = chain(false);
    let (cont, cont_status, cont_evaluations) = chain(true);
    for (k, (a, b)) in plain.iter().zip(&cont).enumerate() {
        assert_eq!(plain_status[k].exit_status, ExitStatus::Converged);
        assert_eq!(
            cont_status[k].exit_status,
            ExitStatus::Converged,
            "solve {k}"
        );
        // Both stop at ‖R‖∞ ≤ 1e-9 on a problem whose Hessian is ≥ 0.2 I: within 1e-7 of each other.
        assert!(max_abs_diff(a, b) < 1e-7, "solve {k}: {a:?} vs {b:?}");
    }
    assert!(
        cont_evaluations < plain_evaluations,
        "evaluations: continued {cont_evaluations} vs plain {plain_evaluations}"
    );
}

#[test]
fn the_first_continued_solve_and_one_after_an_error_are_plain_solves() {
    let mut reference = tracking();
    let mut u_ref = [0.0; N];
    let expected = reference.solve(&[0.5], &mut u_ref, None, None).unwrap();

    // Nothing to continue on a fresh optimizer.
    let mut opt = tracking();
    let mut u = [0.0; N];
    let got = opt.solve_continued(&[0.5], &mut u, None, None).unwrap();
    assert_eq!(
        (u, got.num_inner_iterations),
        (u_ref, expected.num_inner_iterations)
    );

    // A failed call in between uses up the previous solve's state.
    let mut opt = tracking();
    let mut u = [0.0; N];
    opt.solve(&[0.3], &mut u, None, None).unwrap();
    assert!(opt.solve(&[0.3, 1.0], &mut u, None, None).is_err());
    let mut u = [0.0; N];
    let evaluations = opt.problem().evaluations;
    let got = opt.solve_continued(&[0.5], &mut u, None, None).unwrap();
    assert_eq!(u, u_ref);
    assert_eq!(got.cost.to_bits(), expected.cost.to_bits());
    assert_eq!(
        opt.problem().evaluations - evaluations,
        reference.problem().evaluations
    );
}

#[test]
fn no_continuation_after_several_outer_iterations_or_from_another_penalty() {
    // Its last L and pairs belong to ψ at the raised penalty, not to the next problem's start.
    let mut opt = projection_onto_a_box(false);
    let mut u = [0.0, 0.0];
    let first = opt.solve(&[2.5, -0.4], &mut u, None, None).unwrap();
    assert_eq!(first.exit_status, ExitStatus::Converged);
    assert!(first.num_outer_iterations > 1, "{first:?}");
    let y: Vec<f64> = opt.multipliers().to_vec();
    let (u_start, p_next) = (u, [2.4, -0.35]);

    let mut fresh = projection_onto_a_box(false);
    let mut u_ref = u_start;
    let expected = fresh.solve(&p_next, &mut u_ref, Some(&y), None).unwrap();
    let evaluations = opt.problem().evaluations;
    let got = opt
        .solve_continued(&p_next, &mut u, Some(&y), None)
        .unwrap();
    assert_eq!(u, u_ref);
    assert_eq!(got.cost.to_bits(), expected.cost.to_bits());
    assert_eq!(
        opt.problem().evaluations - evaluations,
        fresh.problem().evaluations
    );
    // The closed form: p clipped to the box.
    assert!(max_abs_diff(&u, &[1.0, -0.35]) < 1e-8, "{u:?}");

    // Converged in one outer iteration at c = 1, but the next solve starts at c = 3.
    let mut opt = projection_onto_a_box(false);
    let mut u = [0.0, 0.0];
    let inside = opt.solve(&[0.5, 0.2], &mut u, None, None).unwrap();
    assert_eq!(inside.num_outer_iterations, 1);
    let mut fresh = projection_onto_a_box(false);
    let mut u_ref = u;
    let expected = fresh
        .solve(&[0.6, 0.1], &mut u_ref, None, Some(3.0))
        .unwrap();
    let got = opt
        .solve_continued(&[0.6, 0.1], &mut u, None, Some(3.0))
        .unwrap();
    assert_eq!(u, u_ref);
    assert_eq!(got.num_inner_iterations, expected.num_inner_iterations);
    assert!(max_abs_diff(&u, &[0.6, 0.1]) < 1e-8, "{u:?}");
}

/// Whether the second iterate of a continued solve for `next` (after converging on `first`) is the
/// forward-backward point of the first, i.e. no quasi-Newton step was taken: the carried pairs were
/// dropped (or failed their one trial).
fn first_step_is_the_forward_backward_point(first: f64, next: f64) -> bool {
    let mut opt = tracking();
    let mut u = [0.0; N];
    let st = opt.solve(&[first], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::Converged);
    assert!(st.num_inner_iterations > 2, "{st:?}");
    let (mut u_bar0, mut u1) = (None::<Vec<f64>>, None::<Vec<f64>>);
    opt.solve_continued_observed(&[next], &mut u, None, None, |it| match it.iteration {
        0 => u_bar0 = Some(it.u_bar.to_vec()),
        1 => u1 = Some(it.u.to_vec()),
        _ => {}
    })
    .unwrap();
    u_bar0.expect("iteration 0") == u1.expect("iteration 1")
}

#[test]
fn continued_pairs_are_kept_only_near_the_previous_solution() {
    // A target 5e-9 away: the start is within a few tolerances of stationarity, and the pairs
    // of the solve before (the same problem but for that) give the first step.
    assert!(!first_step_is_the_forward_backward_point(0.56, 0.56 + 5e-9));
    // A target 0.1 away: the pairs describe ψ near the old solution only; dropped.
    assert!(first_step_is_the_forward_backward_point(0.56, 0.46));
}
