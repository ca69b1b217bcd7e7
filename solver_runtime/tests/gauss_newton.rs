//! `Settings::gauss_newton`: PANOC along the Gauss–Newton direction of a staged problem, against
//! the closed-form linear-quadratic solution, PANOC's L-BFGS solutions and the KKT conditions.
// Dense reference algebra reads best with indices.
#![allow(clippy::needless_range_loop)]

mod common;

use atrgen_runtime::constraints::{Ball2, BallInf, Rectangle};
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, Settings, SolverError, StageLayout};
use common::staged::{DoubleIntegrator, NU, NX, N_U, P_MAX, Q, RHO, STAGES, V_MAX};

const P: [f64; 6] = [0.0, 0.2, 0.1, 1.0, 0.0, 0.3]; // x_0 = (0, 0.2, 0.1), x_ref = (1, 0, 0.3)

fn settings(gauss_newton: bool) -> Settings {
    Settings {
        gauss_newton,
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        delta_tolerance: 1e-7,
        max_outer_iterations: 40,
        penalty_update_factor: 5.0,
        initial_penalty: 10.0,
        ..Settings::default()
    }
}

fn optimizer(gauss_newton: bool, limits: bool, bound: f64) -> Optimizer<DoubleIntegrator> {
    let u_set = Box::new(Rectangle::new(Some(vec![-bound; N_U]), Some(vec![bound; N_U])).unwrap());
    let alm = limits.then(|| AlmSets {
        c: Box::new(Rectangle::new(None, Some(vec![P_MAX; STAGES])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    });
    Optimizer::new(
        DoubleIntegrator::new(limits),
        u_set,
        alm,
        settings(gauss_newton),
    )
    .unwrap()
}

/// Solves the n × n system m x = b by Gaussian elimination with partial pivoting.
fn dense_solve(mut m: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))
            .unwrap();
        m.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..n {
            let f = m[row][col] / m[col][col];
            for k in col..n {
                m[row][k] -= f * m[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| m[i][k] * x[k]).sum();
        x[i] = (b[i] - s) / m[i][i];
    }
    x
}

/// The unconstrained minimiser: the cost is ½‖W(x_free + J u − x_ref)‖² + ½ρ‖u‖², x linear in u.
fn linear_quadratic_solution() -> Vec<f64> {
    let free = DoubleIntegrator::rollout(&[0.0; N_U], &P);
    let columns: Vec<_> = (0..N_U)
        .map(|j| {
            let mut e = [0.0; N_U];
            e[j] = 1.0;
            DoubleIntegrator::rollout(&e, &[0.0; 6])
        })
        .collect();
    let mut h = vec![vec![0.0; N_U]; N_U];
    let mut g = vec![0.0; N_U];
    for i in 0..N_U {
        for j in 0..N_U {
            for k in 0..STAGES {
                for s in 0..NX {
                    h[i][j] += columns[i][k][s] * Q[s] * columns[j][k][s];
                }
            }
        }
        h[i][i] += RHO;
        for k in 0..STAGES {
            for s in 0..NX {
                g[i] -= columns[i][k][s] * Q[s] * (free[k][s] - P[NX + s]);
            }
        }
    }
    dense_solve(h, g)
}

#[test]
fn newton_steps_solve_a_linear_quadratic_problem_in_one_iteration() {
    let mut opt = optimizer(true, false, 100.0);
    let mut u = [0.0; N_U];
    let status = opt.solve(&P, &mut u, None, None).unwrap();
    assert_eq!(status.exit_status, ExitStatus::Converged);
    // The model is ψ's exact Hessian: the first step lands on the minimiser.
    assert_eq!(status.num_inner_iterations, 1, "{status:?}");
    let reference = linear_quadratic_solution();
    for (a, b) in u.iter().zip(&reference) {
        assert!((a - b).abs() < 1e-9, "{u:?} against {reference:?}");
    }
}

#[test]
fn with_inputs_on_their_bounds_the_solution_is_the_lbfgs_one_in_fewer_iterations() {
    let bound = 0.5;
    let mut u_gn = [0.0; N_U];
    let mut u_lbfgs = [0.0; N_U];
    let gn = optimizer(true, false, bound)
        .solve(&P, &mut u_gn, None, None)
        .unwrap();
    let lbfgs = optimizer(false, false, bound)
        .solve(&P, &mut u_lbfgs, None, None)
        .unwrap();
    assert_eq!(gn.exit_status, ExitStatus::Converged);
    assert_eq!(lbfgs.exit_status, ExitStatus::Converged);
    assert!(
        u_gn.iter()
            .filter(|v| (v.abs() - bound).abs() < 1e-12)
            .count()
            >= 2,
        "the test wants inputs on the bound: {u_gn:?}"
    );
    for (a, b) in u_gn.iter().zip(&u_lbfgs) {
        assert!((a - b).abs() < 1e-7, "{u_gn:?} against {u_lbfgs:?}");
    }
    assert!(
        gn.num_inner_iterations < lbfgs.num_inner_iterations,
        "Gauss–Newton {} iterations, L-BFGS {}",
        gn.num_inner_iterations,
        lbfgs.num_inner_iterations
    );
    // KKT of the box: the gradient vanishes on the free inputs and points outwards at the bounds.
    let mut problem = DoubleIntegrator::new(false);
    let mut grad = [0.0; N_U];
    atrgen_runtime::ProblemFunctions::cost_gradient(&mut problem, &u_gn, &P, &[], &[], &mut grad)
        .unwrap();
    for (&ui, &gi) in u_gn.iter().zip(&grad) {
        if ui >= bound {
            assert!(gi <= 1e-8, "u {ui} grad {gi}");
        } else if ui <= -bound {
            assert!(gi >= -1e-8, "u {ui} grad {gi}");
        } else {
            assert!(gi.abs() <= 1e-8, "u {ui} grad {gi}");
        }
    }
}

#[test]
fn alm_and_penalty_rows_weigh_in_where_active() {
    let mut u_gn = [0.0; N_U];
    let mut u_lbfgs = [0.0; N_U];
    let p = [0.0, 0.6, 0.0, 1.0, 1.0, 0.0]; // the reference pulls past both limits
    let gn = optimizer(true, true, 5.0)
        .solve(&p, &mut u_gn, None, None)
        .unwrap();
    let lbfgs = optimizer(false, true, 5.0)
        .solve(&p, &mut u_lbfgs, None, None)
        .unwrap();
    assert_eq!(gn.exit_status, ExitStatus::Converged, "{gn:?}");
    assert_eq!(lbfgs.exit_status, ExitStatus::Converged, "{lbfgs:?}");
    for (a, b) in u_gn.iter().zip(&u_lbfgs) {
        assert!((a - b).abs() < 1e-5, "{u_gn:?} against {u_lbfgs:?}");
    }
    let xs = DoubleIntegrator::rollout(&u_gn, &p);
    assert!(
        xs.iter().any(|x| x[0] > P_MAX - 1e-3),
        "the position limit binds: {xs:?}"
    );
    for x in xs {
        assert!(x[0] <= P_MAX + 1e-6, "{xs:?}");
        assert!(x[1] <= V_MAX + 1e-3, "{xs:?}");
    }
    // ψ is piecewise quadratic here (linear dynamics, a quadratic cost, an affine F1 row and a
    // max(0, affine) F2 row) and the model with every active row's weight is its exact Hessian
    // on each piece: an inner solve takes a step or two per change of the active rows. A
    // wrong weight, or a factorization kept across an F2 row switching on or off, converges
    // linearly instead (118 iterations with the latter, against 23).
    assert!(
        gn.num_inner_iterations <= 4 * gn.num_outer_iterations,
        "Gauss–Newton {gn:?}"
    );
    assert!(
        gn.num_inner_iterations < lbfgs.num_inner_iterations,
        "Gauss–Newton {} iterations, L-BFGS {}",
        gn.num_inner_iterations,
        lbfgs.num_inner_iterations
    );
}

fn invalid_field(result: Result<Optimizer<DoubleIntegrator>, SolverError>) -> &'static str {
    match result {
        Err(SolverError::InvalidSettings { field, .. }) => field,
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("accepted"),
    }
}

#[test]
fn gauss_newton_needs_a_stage_layout_and_a_box() {
    let unstaged = DoubleIntegrator {
        staged: false,
        ..DoubleIntegrator::new(false)
    };
    let u_box = || Box::new(Rectangle::new(Some(vec![-1.0; N_U]), Some(vec![1.0; N_U])).unwrap());
    assert_eq!(
        invalid_field(Optimizer::new(unstaged, u_box(), None, settings(true))),
        "gauss_newton"
    );
    let ball = Box::new(Ball2::new(None, 1.0).unwrap());
    assert_eq!(
        invalid_field(Optimizer::new(
            DoubleIntegrator::new(false),
            ball,
            None,
            settings(true)
        )),
        "gauss_newton"
    );
    // Without the setting neither matters.
    let unstaged = DoubleIntegrator {
        staged: false,
        ..DoubleIntegrator::new(false)
    };
    assert!(Optimizer::new(unstaged, u_box(), None, settings(false)).is_ok());
}

#[test]
fn a_stage_layout_that_does_not_fit_the_problem_is_refused() {
    let u_box = || Box::new(Rectangle::new(Some(vec![-1.0; N_U]), Some(vec![1.0; N_U])).unwrap());
    let alm = || AlmSets {
        c: Box::new(Rectangle::new(None, Some(vec![P_MAX; STAGES])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    type Edit = fn(&mut StageLayout);
    let edits: [(&str, Edit); 7] = [
        ("no states", |l| l.nx = 0),
        ("no inputs", |l| l.nu = 0),
        ("stages * nu != n_u", |l| l.stages -= 1),
        ("an F1 row too few", |l| {
            l.f1_stages.pop();
        }),
        ("an F2 row too many", |l| l.f2_stages.push(1)),
        ("an F1 row after the last stage", |l| {
            l.f1_stages[0] = STAGES + 1
        }),
        ("an F2 row after the last stage", |l| {
            l.f2_stages[0] = STAGES + 1
        }),
    ];
    for (what, edit) in edits {
        let problem = DoubleIntegrator {
            edit_layout: edit,
            ..DoubleIntegrator::new(true)
        };
        let result = Optimizer::new(problem, u_box(), Some(alm()), settings(true));
        assert_eq!(invalid_field(result), "gauss_newton", "{what}");
    }
    // The layout as given is accepted, with its rows at stages 1..=N (N itself included).
    let at_last = DoubleIntegrator {
        edit_layout: |l| l.f1_stages[0] = STAGES,
        ..DoubleIntegrator::new(true)
    };
    assert!(Optimizer::new(at_last, u_box(), Some(alm()), settings(true)).is_ok());
    // C and Y must both be boxes for the rows' weights.
    for (c, y) in [(true, false), (false, true)] {
        let sets = AlmSets {
            c: if c {
                Box::new(Rectangle::new(None, Some(vec![P_MAX; STAGES])).unwrap())
            } else {
                Box::new(Ball2::new(None, 1.0).unwrap())
            },
            y: if y {
                Box::new(BallInf::new(None, 1e6).unwrap())
            } else {
                Box::new(Ball2::new(None, 1e6).unwrap())
            },
        };
        let result = Optimizer::new(
            DoubleIntegrator::new(true),
            u_box(),
            Some(sets),
            settings(true),
        );
        assert_eq!(
            invalid_field(result),
            "gauss_newton",
            "C box {c}, Y box {y}"
        );
    }
}

#[test]
fn the_cache_size_counts_the_gauss_newton_buffers() {
    let (n, nx, nu, rows) = (STAGES, NX, NU, STAGES); // an F1 and an F2 row at every stage
    let model = n * (2 * nx * nx + 2 * nx * nu + nu * nu) + 2 * rows * (nx + nu) + 2 * rows;
    let with_rows_added = n * (nx * nx + nu * nu + nu * nx); // Q, R, S
    let weights = 5 * rows + 3 * rows; // F1: weights, t, w, noted, factored; F2: weights, noted, factored
    let fixed_and_step = 2 * n * nu;
    let recursion = 3 * nx * nx + 4 * nx + 3 * nu * nx + nu * nu + 2 * nu // one stage's workspace
        + n * nu * (nx + 1) // the gains and offsets
        + n * (2 * nu * nu + 2 * nu * nx); // the kept factorization
    let extra = model + with_rows_added + weights + fixed_and_step + recursion;
    let gn = optimizer(true, true, 1.0).cache_size_floats();
    let lbfgs = optimizer(false, true, 1.0).cache_size_floats();
    assert_eq!(gn - lbfgs, extra);
}

#[test]
fn a_continued_solve_reuses_the_factorization_and_an_explicit_one_does_not() {
    // Linear dynamics, quadratic cost: the kept factorization is exact for any x_0 and x_ref,
    // so a continued solve at a new parameter needs no new model and still lands on the
    // minimiser in one step.
    let mut opt = optimizer(true, false, 100.0);
    let mut u = [0.0; N_U];
    opt.solve(&P, &mut u, None, None).unwrap();
    let models = opt.problem().models;
    assert!(models >= 1);
    let p2 = [0.05, 0.25, 0.0, 1.0, 0.0, -0.2];
    let status = opt.solve_continued(&p2, &mut u, None, None).unwrap();
    assert_eq!(status.exit_status, ExitStatus::Converged);
    assert_eq!(
        opt.problem().models,
        models,
        "a continued solve made a new model"
    );
    let mut fresh = optimizer(true, false, 100.0);
    let mut u_fresh = [0.0; N_U];
    fresh.solve(&p2, &mut u_fresh, None, None).unwrap();
    for (a, b) in u.iter().zip(&u_fresh) {
        assert!((a - b).abs() < 1e-9, "{u:?} against {u_fresh:?}");
    }
    // `solve` depends on its arguments only: from a start that needs a step it makes its own
    // model instead of reusing the kept factorization.
    let mut u0 = [0.0; N_U];
    opt.solve(&P, &mut u0, None, None).unwrap();
    assert_eq!(opt.problem().models, models + 1);
}

#[test]
fn a_penalty_only_problem_takes_newton_steps_too() {
    // F2 alone (the speed limit as a penalty): ψ's fused penalty evaluation notes the weights
    // as the ALM one does, so the model is used there as well.
    let problem = |_: ()| DoubleIntegrator {
        speed_only: true,
        ..DoubleIntegrator::new(true)
    };
    let u_box = || Box::new(Rectangle::new(Some(vec![-5.0; N_U]), Some(vec![5.0; N_U])).unwrap());
    let p = [0.0, 0.6, 0.0, 1.0, 1.0, 0.0];
    let mut u_gn = [0.0; N_U];
    let mut u_lbfgs = [0.0; N_U];
    // The penalty form leaves a violation ~ λ/c: looser tolerances than the ALM tests'.
    let loose = |gauss_newton| Settings {
        tolerance: 1e-6,
        initial_tolerance: 1e-6,
        delta_tolerance: 1e-5,
        ..settings(gauss_newton)
    };
    let gn = Optimizer::new(problem(()), u_box(), None, loose(true))
        .unwrap()
        .solve(&p, &mut u_gn, None, None)
        .unwrap();
    let lbfgs = Optimizer::new(problem(()), u_box(), None, loose(false))
        .unwrap()
        .solve(&p, &mut u_lbfgs, None, None)
        .unwrap();
    // At penalty 7.8e5 ψ is so ill-conditioned that L-BFGS does not certify the inner tolerance
    // within 40 × 500 iterations, though it reaches the same cost; the model has the penalty's
    // curvature and converges in about ten.
    assert_eq!(gn.exit_status, ExitStatus::Converged, "{gn:?}");
    // ψ is piecewise quadratic and the model exact on each piece (see the ALM test above).
    assert!(
        gn.num_inner_iterations <= 2 * gn.num_outer_iterations,
        "Gauss–Newton {gn:?}"
    );
    assert!(
        (gn.cost - lbfgs.cost).abs() <= 1e-8 * gn.cost,
        "{gn:?} against {lbfgs:?}"
    );
    for (a, b) in u_gn.iter().zip(&u_lbfgs) {
        assert!((a - b).abs() < 1e-5, "{u_gn:?} against {u_lbfgs:?}");
    }
    let xs = DoubleIntegrator::rollout(&u_gn, &p);
    assert!(
        xs.iter().any(|x| x[1] > V_MAX - 1e-2),
        "the speed limit binds: {xs:?}"
    );
    assert!(
        gn.num_inner_iterations < lbfgs.num_inner_iterations,
        "Gauss–Newton {} iterations, L-BFGS {}",
        gn.num_inner_iterations,
        lbfgs.num_inner_iterations
    );
}
