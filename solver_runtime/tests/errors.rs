//! Every error path, asserted by variant (and the messages they print), and early exits.

mod common;

use atrgen_runtime::constraints::{Ball2, FiniteSet, NoConstraints, Rectangle, Sphere2};
use atrgen_runtime::Constraint;
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, Settings, SolverError};
use common::{rosenbrock, Fns};
use std::time::Duration;

fn field_of(e: SolverError) -> &'static str {
    match e {
        SolverError::InvalidSettings { field, .. } => field,
        other => panic!("expected InvalidSettings, got {other:?}"),
    }
}

#[test]
fn every_invalid_setting_is_named() {
    let d = Settings::default();
    assert_eq!(d.validate(), Ok(()));
    let cases: Vec<(Settings, &str)> = vec![
        (
            Settings {
                tolerance: 0.0,
                ..d
            },
            "tolerance",
        ),
        (
            Settings {
                tolerance: f64::NAN,
                ..d
            },
            "tolerance",
        ),
        (
            Settings {
                delta_tolerance: -1.0,
                ..d
            },
            "delta_tolerance",
        ),
        (
            Settings {
                initial_tolerance: f64::INFINITY,
                ..d
            },
            "initial_tolerance",
        ),
        (
            Settings {
                initial_tolerance: 1e-6,
                ..d
            },
            "initial_tolerance",
        ), // < tolerance
        (
            Settings {
                tolerance_update_factor: 0.0,
                ..d
            },
            "tolerance_update_factor",
        ),
        (
            Settings {
                tolerance_update_factor: 1.5,
                ..d
            },
            "tolerance_update_factor",
        ),
        (
            Settings {
                initial_penalty: 0.0,
                ..d
            },
            "initial_penalty",
        ),
        (
            Settings {
                penalty_update_factor: 1.0,
                ..d
            },
            "penalty_update_factor",
        ),
        (
            Settings {
                penalty_update_factor: f64::INFINITY,
                ..d
            },
            "penalty_update_factor",
        ),
        (
            Settings {
                sufficient_decrease_coefficient: 1.0,
                ..d
            },
            "sufficient_decrease_coefficient",
        ),
        (
            Settings {
                sufficient_decrease_coefficient: 0.0,
                ..d
            },
            "sufficient_decrease_coefficient",
        ),
        (
            Settings {
                max_outer_iterations: 0,
                ..d
            },
            "max_outer_iterations",
        ),
        (
            Settings {
                max_inner_iterations: 0,
                ..d
            },
            "max_inner_iterations",
        ),
        (
            Settings {
                max_duration: Duration::ZERO,
                ..d
            },
            "max_duration",
        ),
        (
            Settings {
                max_duration: Duration::from_secs(2_000_000_000),
                ..d
            },
            "max_duration",
        ),
        (
            Settings {
                lbfgs_memory: 0,
                ..d
            },
            "lbfgs_memory",
        ),
        (
            Settings {
                lbfgs_memory: 1001,
                ..d
            },
            "lbfgs_memory",
        ),
    ];
    for (s, field) in cases {
        assert_eq!(field_of(s.validate().unwrap_err()), field, "{s:?}");
        // The optimizer refuses them at construction too.
        let r = Optimizer::new(
            Fns::unconstrained(2, 2, rosenbrock),
            Box::new(NoConstraints::new()),
            None,
            s,
        );
        assert_eq!(field_of(r.err().unwrap()), field);
    }
    // Boundary values that are allowed.
    let ok = Settings {
        tolerance_update_factor: 1.0,
        initial_tolerance: d.tolerance,
        ..d
    };
    assert_eq!(ok.validate(), Ok(()));
    let msg = Settings {
        tolerance: -2.0,
        ..d
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert_eq!(
        msg,
        "invalid tolerance: got -2, expected a finite number > 0"
    );
}

fn f1_problem(n_f1: usize) -> Fns {
    fn cost(u: &[f64], _: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        g.copy_from_slice(u);
        0.5 * u.iter().map(|v| v * v).sum::<f64>()
    }
    Fns::new(2, 0, n_f1, 0, cost, |_, _, _, _| {})
}

fn ball(n: Option<usize>) -> Box<Ball2> {
    Box::new(Ball2::new(n.map(|n| vec![0.0; n]), 1.0).unwrap())
}

#[test]
fn construction_errors_by_variant() {
    let s = Settings::default();
    let e = Optimizer::new(f1_problem(0), ball(Some(3)), None, s)
        .err()
        .unwrap();
    assert_eq!(
        e,
        SolverError::DimensionMismatch {
            what: "U",
            expected: 2,
            got: 3
        }
    );
    assert_eq!(e.to_string(), "U: got length 3, expected 2");

    let e = Optimizer::new(f1_problem(2), ball(None), None, s)
        .err()
        .unwrap();
    assert_eq!(field_of(e), "alm_sets");
    let sets = || AlmSets {
        c: ball(None),
        y: ball(None),
    };
    let e = Optimizer::new(f1_problem(0), ball(None), Some(sets()), s)
        .err()
        .unwrap();
    assert_eq!(field_of(e), "alm_sets");

    let e = Optimizer::new(
        f1_problem(2),
        ball(None),
        Some(AlmSets {
            c: ball(Some(4)),
            y: ball(None),
        }),
        s,
    );
    assert_eq!(
        e.err().unwrap(),
        SolverError::DimensionMismatch {
            what: "C",
            expected: 2,
            got: 4
        }
    );
    let e = Optimizer::new(
        f1_problem(2),
        ball(None),
        Some(AlmSets {
            c: ball(None),
            y: ball(Some(1)),
        }),
        s,
    );
    assert_eq!(
        e.err().unwrap(),
        SolverError::DimensionMismatch {
            what: "Y",
            expected: 2,
            got: 1
        }
    );

    let nonconvex = Box::new(FiniteSet::new(vec![vec![0.0, 0.0], vec![1.0, 1.0]]).unwrap());
    let e = Optimizer::new(
        f1_problem(2),
        ball(None),
        Some(AlmSets {
            c: nonconvex,
            y: ball(None),
        }),
        s,
    );
    assert_eq!(field_of(e.err().unwrap()), "alm_sets.c");

    // Y must be compact and convex: unbounded and nonconvex multiplier sets are refused.
    let unbounded_y: [Box<dyn Constraint>; 3] = [
        Box::new(NoConstraints),
        Box::new(Rectangle::new(Some(vec![0.0, 0.0]), None).unwrap()),
        Box::new(Sphere2::new(None, 1.0).unwrap()),
    ];
    for y in unbounded_y {
        let e = Optimizer::new(
            f1_problem(2),
            ball(None),
            Some(AlmSets { c: ball(None), y }),
            s,
        );
        assert_eq!(field_of(e.err().unwrap()), "alm_sets.y");
    }

    let empty = Fns::unconstrained(0, 0, |_, _, _, _, _| 0.0);
    assert_eq!(
        field_of(Optimizer::new(empty, ball(None), None, s).err().unwrap()),
        "n_u"
    );

    assert!(Optimizer::new(f1_problem(2), ball(None), Some(sets()), s).is_ok());
}

#[test]
fn solve_errors_by_variant() {
    let sets = AlmSets {
        c: ball(None),
        y: ball(None),
    };
    let mut opt =
        Optimizer::new(f1_problem(2), ball(None), Some(sets), Settings::default()).unwrap();
    let mut u = [0.5, 0.5];
    assert_eq!(
        opt.solve(&[1.0], &mut u, None, None).unwrap_err(),
        SolverError::DimensionMismatch {
            what: "parameter",
            expected: 0,
            got: 1
        }
    );
    assert_eq!(
        opt.solve(&[], &mut [0.0; 3], None, None).unwrap_err(),
        SolverError::DimensionMismatch {
            what: "initial guess",
            expected: 2,
            got: 3
        }
    );
    assert_eq!(
        opt.solve(&[], &mut u, Some(&[1.0]), None).unwrap_err(),
        SolverError::DimensionMismatch {
            what: "initial multipliers",
            expected: 2,
            got: 1
        }
    );
    assert_eq!(
        opt.solve(&[], &mut [f64::NAN, 0.0], None, None)
            .unwrap_err(),
        SolverError::NotFiniteComputation {
            what: "initial guess"
        }
    );
    assert_eq!(
        opt.solve(&[], &mut u, Some(&[0.0, f64::INFINITY]), None)
            .unwrap_err(),
        SolverError::NotFiniteComputation {
            what: "initial multipliers"
        }
    );
    for c0 in [0.0, -1.0, f64::NAN] {
        assert_eq!(
            field_of(opt.solve(&[], &mut u, None, Some(c0)).unwrap_err()),
            "initial penalty c0"
        );
    }
    // The optimizer is still usable after rejected calls.
    assert_eq!(
        opt.solve(&[], &mut u, None, None).unwrap().exit_status,
        ExitStatus::Converged
    );
}

#[test]
fn non_finite_cost_gradient_or_constraints_are_errors() {
    let nan_cost = Fns::unconstrained(2, 0, |_, _, _, _, g| {
        g.fill(0.0);
        f64::NAN
    });
    let mut opt = Optimizer::new(
        nan_cost,
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    let e = opt.solve(&[], &mut [1.0, 2.0], None, None).unwrap_err();
    assert_eq!(e, SolverError::NotFiniteComputation { what: "cost" });
    assert_eq!(
        e.to_string(),
        "non-finite value (NaN or infinity) in the cost"
    );

    let inf_grad = Fns::unconstrained(2, 0, |_, _, _, _, g| {
        g[0] = 1.0;
        g[1] = f64::INFINITY;
        1.0
    });
    let mut opt = Optimizer::new(
        inf_grad,
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    let e = opt.solve(&[], &mut [1.0, 2.0], None, None).unwrap_err();
    assert_eq!(e, SolverError::NotFiniteComputation { what: "gradient" });

    let nan_f2 = Fns::new(2, 0, 0, 1, rosenbrock_like, |_, _, _, f2| f2[0] = f64::NAN);
    fn rosenbrock_like(u: &[f64], _: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
        g.copy_from_slice(u);
        0.0
    }
    let mut opt = Optimizer::new(
        nan_f2,
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    let e = opt.solve(&[], &mut [1.0, 2.0], None, None).unwrap_err();
    assert_eq!(
        e,
        SolverError::NotFiniteComputation {
            what: "constraints"
        }
    );

    // A parameter that makes the cost NaN is rejected before any evaluation.
    let mut opt = Optimizer::new(
        Fns::unconstrained(2, 2, rosenbrock),
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    let e = opt
        .solve(&[f64::NAN, 100.0], &mut [0.0, 0.0], None, None)
        .unwrap_err();
    assert_eq!(e, SolverError::NotFiniteComputation { what: "parameter" });
}

#[test]
fn errors_from_the_problem_are_passed_through() {
    struct Failing;
    impl atrgen_runtime::ProblemFunctions for Failing {
        fn dimensions(&self) -> atrgen_runtime::Dimensions {
            atrgen_runtime::Dimensions {
                n_u: 1,
                n_p: 0,
                n_f1: 0,
                n_f2: 1,
            }
        }
        fn constraints(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
            _: &mut [f64],
        ) -> Result<(), SolverError> {
            Err(SolverError::ProjectionFailed { what: "test" })
        }
        fn cost_gradient(
            &mut self,
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &[f64],
            _: &mut [f64],
        ) -> Result<f64, SolverError> {
            Ok(0.0)
        }
    }
    let mut opt = Optimizer::new(
        Failing,
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    assert_eq!(
        opt.solve(&[], &mut [0.0], None, None).unwrap_err(),
        SolverError::ProjectionFailed { what: "test" }
    );
}

fn box_set() -> Box<Rectangle> {
    Box::new(Rectangle::new(Some(vec![-2.0, -2.0]), Some(vec![2.0, 2.0])).unwrap())
}

#[test]
fn iteration_budget_gives_not_converged_iterations_and_a_point_in_u() {
    let s = Settings {
        max_inner_iterations: 3,
        max_outer_iterations: 1,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(Fns::unconstrained(2, 2, rosenbrock), box_set(), None, s).unwrap();
    let mut u = [-1.2, 1.0];
    let st = opt.solve(&[1.0, 100.0], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::NotConvergedIterations);
    assert_eq!(st.exit_status.to_string(), "NotConvergedIterations");
    assert_eq!(st.num_inner_iterations, 3);
    assert_eq!(st.num_outer_iterations, 1);
    assert!(u.iter().all(|v| v.is_finite() && v.abs() <= 2.0));
    // The returned point is the best one seen: its cost is below the start's (24.2).
    assert!(st.cost < 24.2 && st.cost.is_finite(), "{st:?}");

    // Outer budget: a penalty problem that needs many penalty increases.
    fn cost(u: &[f64], _: &[f64], _: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
        g[0] = 2.0 * u[0] + w2[0];
        u[0] * u[0]
    }
    let s = Settings {
        max_outer_iterations: 2,
        ..Settings::default()
    };
    let mut opt = Optimizer::new(
        Fns::new(1, 0, 0, 1, cost, |u, _, _, f2| f2[0] = u[0] - 1.0),
        Box::new(NoConstraints::new()),
        None,
        s,
    )
    .unwrap();
    let st = opt.solve(&[], &mut [0.0], None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::NotConvergedIterations);
    assert_eq!(st.num_outer_iterations, 2);
    assert!(st.f2_norm > 1e-4);
}

#[test]
fn time_budget_gives_not_converged_out_of_time() {
    let s = Settings {
        max_duration: Duration::from_nanos(1),
        ..Settings::default()
    };
    let mut opt = Optimizer::new(Fns::unconstrained(2, 2, rosenbrock), box_set(), None, s).unwrap();
    let mut u = [-1.2, 1.0];
    let st = opt.solve(&[1.0, 100.0], &mut u, None, None).unwrap();
    assert_eq!(st.exit_status, ExitStatus::NotConvergedOutOfTime);
    assert_eq!(st.exit_status.to_string(), "NotConvergedOutOfTime");
    assert!(u.iter().all(|v| v.is_finite() && v.abs() <= 2.0));
    assert!(st.cost.is_finite());
}
