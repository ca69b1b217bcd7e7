//! A solve given explicit starts (u, y0, c0) does not depend on the solves before it on the same
//! optimizer: the cache keeps L, γ and the L-BFGS pairs of the last inner solve, and none of it
//! may leak into the next solve. The in-process object shared by threads relies on this
//! (tests/test_inprocess.py); a warm start that reused the previous solve's L broke it
//! (docs/BENCHMARKS.md, 2026-12-15, evaluations per solve).

mod common;

use atrgen_runtime::constraints::Rectangle;
use atrgen_runtime::{ExitStatus, Optimizer, Settings};
use common::{projection_onto_a_box, Fns};

#[test]
fn a_solve_with_explicit_starts_does_not_depend_on_the_solves_before_it() {
    for exact_penalty in [false, true] {
        let (p, u0, y0) = ([2.5, -0.4], [0.2, 0.1], [0.5, 0.0]);
        let mut fresh = projection_onto_a_box(exact_penalty);
        let mut u_ref = u0;
        let reference = fresh.solve(&p, &mut u_ref, Some(&y0), Some(10.0)).unwrap();
        assert_eq!(reference.exit_status, ExitStatus::Converged);
        let evaluations = fresh.problem().evaluations;

        // After solves of one and of several outer iterations (their last L, γ and pairs are
        // in the cache).
        let mut opt = projection_onto_a_box(exact_penalty);
        for q in [
            [3.0, -0.5],
            [0.3, 0.2],
            [-4.0, 2.0],
            [0.2, 0.1],
            [0.25, 0.1],
        ] {
            let mut u = [0.0, 0.0];
            let st = opt.solve(&q, &mut u, None, Some(2.0)).unwrap();
            assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
        }
        // A continued solve leaves its L, γ and pairs for the next continued one; an explicit
        // solve must not see them.
        let mut u = [0.25, 0.1];
        let y: Vec<f64> = opt.multipliers().to_vec();
        let st = opt
            .solve_continued(&[0.26, 0.1], &mut u, Some(&y), Some(2.0))
            .unwrap();
        assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
        let before = opt.problem().evaluations;
        let mut u = u0;
        let again = opt.solve(&p, &mut u, Some(&y0), Some(10.0)).unwrap();
        assert_eq!(u, u_ref, "exact_penalty = {exact_penalty}");
        assert_eq!(opt.problem().evaluations - before, evaluations);
        assert_eq!(again.num_inner_iterations, reference.num_inner_iterations);
        assert_eq!(again.num_outer_iterations, reference.num_outer_iterations);
        assert_eq!(again.cost.to_bits(), reference.cost.to_bits());
        assert_eq!(opt.multipliers(), fresh.multipliers());
    }
}

#[test]
fn an_unconstrained_solve_does_not_depend_on_the_solves_before_it() {
    // Rosenbrock in a box: nonquadratic, so stale curvature pairs or a stale L would change the
    // path (bit for bit).
    let new = || {
        let u_set = Rectangle::new(Some(vec![-2.0, -2.0]), Some(vec![2.0, 2.0])).unwrap();
        let s = Settings {
            tolerance: 1e-9,
            initial_tolerance: 1e-9,
            ..Settings::default()
        };
        Optimizer::new(
            Fns::unconstrained(2, 2, common::rosenbrock),
            Box::new(u_set),
            None,
            s,
        )
        .unwrap()
    };
    let (p, u0) = ([1.05, 100.0], [-1.0, 1.5]);
    let mut fresh = new();
    let mut u_ref = u0;
    let reference = fresh.solve(&p, &mut u_ref, None, Some(1.0)).unwrap();
    assert_eq!(reference.exit_status, ExitStatus::Converged);
    let mut opt = new();
    for (q, start) in [([1.0, 100.0], [-1.2, 1.0]), ([0.9, 50.0], [1.5, -0.5])] {
        let mut u = start;
        let st = opt.solve(&q, &mut u, None, Some(1.0)).unwrap();
        assert_eq!(st.exit_status, ExitStatus::Converged, "{st:?}");
    }
    let mut u = u0;
    let again = opt.solve(&p, &mut u, None, Some(1.0)).unwrap();
    assert_eq!(u, u_ref);
    assert_eq!(again.num_inner_iterations, reference.num_inner_iterations);
    assert_eq!(again.cost.to_bits(), reference.cost.to_bits());
}
