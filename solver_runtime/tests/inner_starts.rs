//! What an inner solve takes over from the one before it within a solve.
//!
//! With per-constraint penalties and the shared c unchanged, an outer iteration after a
//! converged one continues with its L, γ and L-BFGS pairs; otherwise it starts afresh
//! (finite-difference estimate, empty memory). Seen from outside: with an empty memory the
//! first PANOC step is the forward-backward point itself (u_1 = ū_0, bit for bit), with kept
//! pairs it is a quasi-Newton step; and a kept L is the previous one doubled j ≥ 0 times by
//! the backtracking. Nothing is carried from one solve to the next: a solve with explicit
//! starts gives the same answer whatever was solved before (the in-process object shared by
//! threads relies on it, tests/test_inprocess.py).

mod common;

use atrgen_runtime::constraints::{BallInf, Rectangle};
use atrgen_runtime::{AlmSets, ExitStatus, Optimizer, PanocIterate, Settings, SolverStatus};
use common::Fns;

/// What a solve showed: its status, each outer iteration's first iterates, the evaluations.
struct Run {
    status: SolverStatus,
    outers: Vec<Outer>,
    evaluations: usize,
}
/// One outer iteration as its iterates showed it.
#[derive(Debug, Default)]
struct Outer {
    /// The shared penalty c.
    penalty: f64,
    first_lip: f64,
    last_lip: f64,
    /// ū of iteration 0 and u of iteration 1 (when there was one).
    u_bar_0: Vec<f64>,
    u_1: Option<Vec<f64>>,
}

impl Outer {
    /// Whether the first step went to ū_0 (no quasi-Newton direction: the memory was empty).
    fn first_step_to_u_bar(&self) -> Option<bool> {
        self.u_1.as_ref().map(|u1| *u1 == self.u_bar_0)
    }
}

fn run(
    opt: &mut Optimizer<Fns>,
    p: &[f64],
    u: &mut [f64],
    y0: Option<&[f64]>,
    c0: Option<f64>,
) -> Run {
    let before = opt.problem().evaluations;
    let mut outers: Vec<Outer> = Vec::new();
    let status = opt
        .solve_observed(p, u, y0, c0, |it: &PanocIterate<'_>| {
            if it.iteration == 0 {
                outers.push(Outer {
                    penalty: it.penalty,
                    first_lip: it.lipschitz,
                    u_bar_0: it.u_bar.to_vec(),
                    ..Outer::default()
                });
            }
            let o = outers.last_mut().unwrap();
            o.last_lip = it.lipschitz;
            if it.iteration == 1 {
                o.u_1 = Some(it.u.to_vec());
            }
        })
        .unwrap();
    Run {
        status,
        outers,
        evaluations: opt.problem().evaluations - before,
    }
}

/// Whether `l` is `base` doubled j ≥ 0 times (exact in floating point).
fn is_doubling_of(l: f64, base: f64) -> bool {
    (0..=80).any(|j| (base * 2f64.powi(j)).to_bits() == l.to_bits())
}

fn settings() -> Settings {
    Settings {
        tolerance: 1e-9,
        initial_tolerance: 1e-9,
        ..Settings::default()
    }
}

/// ½‖u − p‖², F1 = u.
fn projection_cost(u: &[f64], p: &[f64], w1: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    let mut f = 0.0;
    for i in 0..u.len() {
        g[i] = u[i] - p[i] + w1[i];
        f += 0.5 * (u[i] - p[i]).powi(2);
    }
    f
}

fn identity_f1(u: &[f64], _: &[f64], f1: &mut [f64], _: &mut [f64]) {
    f1.copy_from_slice(u);
}

/// Projection of p onto the box [-1, 1]², the box as ALM constraints F1 = u ∈ C; one shared
/// penalty c, or with `exact_penalty` one c_k per constraint (C and Y are boxes).
fn projection_onto_a_box_with(exact_penalty: bool) -> Optimizer<Fns> {
    let u_set = Rectangle::new(Some(vec![-10.0; 2]), Some(vec![10.0; 2])).unwrap();
    let sets = AlmSets {
        c: Box::new(Rectangle::new(Some(vec![-1.0; 2]), Some(vec![1.0; 2])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    let s = Settings {
        initial_penalty: 1.0,
        penalty_update_factor: 5.0,
        max_outer_iterations: 50,
        delta_tolerance: 1e-9,
        exact_penalty,
        ..settings()
    };
    let fns = Fns::new(2, 2, 2, 0, projection_cost, identity_f1);
    Optimizer::new(fns, Box::new(u_set), Some(sets), s).unwrap()
}

fn projection_onto_a_box() -> Optimizer<Fns> {
    projection_onto_a_box_with(false)
}

/// Whether `next` continued from `prev`: its first L is prev's last, doubled j ≥ 0 times.
fn continued(prev: &Outer, next: &Outer) -> bool {
    is_doubling_of(next.first_lip, prev.last_lip)
}

#[test]
fn per_constraint_penalties_continue_with_the_l_and_the_pairs_of_the_previous_outer_iteration() {
    let mut opt = projection_onto_a_box_with(true);
    let mut u = [0.0, 0.0];
    let run = run(&mut opt, &[3.0, -0.5], &mut u, None, None);
    assert_eq!(
        run.status.exit_status,
        ExitStatus::Converged,
        "{:?}",
        run.status
    );
    assert!(
        (u[0] - 1.0).abs() < 1e-6 && (u[1] + 0.5).abs() < 1e-6,
        "{u:?}"
    );
    assert!(run.outers.len() > 2, "{:?}", run.status);
    // Outer iteration 0 starts afresh: an empty memory, so its first step is to ū_0.
    assert_eq!(run.outers[0].first_step_to_u_bar(), Some(true));
    let mut quasi_newton_first_steps = 0;
    for w in run.outers.windows(2) {
        // c (shared) never changes here: only the violated constraint's c_k grows.
        assert_eq!(w[1].penalty, w[0].penalty);
        assert!(
            continued(&w[0], &w[1]),
            "{} after {}",
            w[1].first_lip,
            w[0].last_lip
        );
        if w[1].first_step_to_u_bar() == Some(false) {
            quasi_newton_first_steps += 1;
        }
    }
    // The kept pairs give a quasi-Newton direction at once (an empty memory never does).
    assert!(quasi_newton_first_steps > 0, "{:?}", run.outers);
    // One evaluation at each outer iteration's start and none for an estimate after the first:
    // fewer than the same solve would need with the estimate and an empty memory each time.
    let mut shared = projection_onto_a_box();
    let mut u_shared = [0.0, 0.0];
    let reference = self::run(&mut shared, &[3.0, -0.5], &mut u_shared, None, None);
    assert!((u_shared[0] - 1.0).abs() < 1e-6, "{u_shared:?}");
    assert!(
        run.evaluations < reference.evaluations,
        "{} vs {}",
        run.evaluations,
        reference.evaluations
    );
}

#[test]
fn a_shared_penalty_starts_every_outer_iteration_afresh() {
    // c grows for every constraint at once (the curvature of every active one changes): a new
    // estimate and an empty memory at each outer iteration.
    let mut opt = projection_onto_a_box();
    let mut u = [0.0, 0.0];
    let run = run(&mut opt, &[3.0, -0.5], &mut u, None, None);
    assert_eq!(
        run.status.exit_status,
        ExitStatus::Converged,
        "{:?}",
        run.status
    );
    assert!(run.outers.len() > 2, "{:?}", run.status);
    for o in &run.outers {
        assert_ne!(o.first_step_to_u_bar(), Some(false), "{o:?}");
    }
    for w in run.outers.windows(2) {
        assert!(
            !continued(&w[0], &w[1]),
            "{} after {}",
            w[1].first_lip,
            w[0].last_lip
        );
    }
}

/// ½‖u − p‖² + F2 = u0 − u1 as a penalty (so c grows while it is violated), F1 = u in the box
/// [-1, 1]² with per-constraint penalties.
fn box_and_penalty_cost(u: &[f64], p: &[f64], w1: &[f64], w2: &[f64], g: &mut [f64]) -> f64 {
    g[0] = u[0] - p[0] + w1[0] + w2[0];
    g[1] = u[1] - p[1] + w1[1] - w2[0];
    0.5 * ((u[0] - p[0]).powi(2) + (u[1] - p[1]).powi(2))
}

fn box_and_penalty_constraints(u: &[f64], _: &[f64], f1: &mut [f64], f2: &mut [f64]) {
    f1.copy_from_slice(u);
    f2[0] = u[0] - u[1];
}

#[test]
fn per_constraint_penalties_start_afresh_where_the_shared_penalty_grew() {
    let u_set = Rectangle::new(Some(vec![-10.0; 2]), Some(vec![10.0; 2])).unwrap();
    let sets = AlmSets {
        c: Box::new(Rectangle::new(Some(vec![-1.0; 2]), Some(vec![1.0; 2])).unwrap()),
        y: Box::new(BallInf::new(None, 1e6).unwrap()),
    };
    let s = Settings {
        initial_penalty: 1.0,
        penalty_update_factor: 5.0,
        max_outer_iterations: 50,
        delta_tolerance: 1e-7,
        exact_penalty: true,
        ..settings()
    };
    let fns = Fns::new(
        2,
        2,
        2,
        1,
        box_and_penalty_cost,
        box_and_penalty_constraints,
    );
    let mut opt = Optimizer::new(fns, Box::new(u_set), Some(sets), s).unwrap();
    let mut u = [0.0, 0.0];
    // The minimiser on u0 = u1 is (p0 + p1)/2 = 0.5 on both, inside the box.
    let run = run(&mut opt, &[3.0, -2.0], &mut u, None, None);
    assert_eq!(
        run.status.exit_status,
        ExitStatus::Converged,
        "{:?}",
        run.status
    );
    assert!(
        (u[0] - 0.5).abs() < 1e-5 && (u[1] - 0.5).abs() < 1e-5,
        "{u:?}"
    );
    let grew = run
        .outers
        .windows(2)
        .filter(|w| w[1].penalty > w[0].penalty)
        .count();
    assert!(grew > 0, "{:?}", run.outers);
    for w in run.outers.windows(2) {
        if w[1].penalty > w[0].penalty {
            assert_ne!(w[1].first_step_to_u_bar(), Some(false), "{:?}", w[1]);
            assert!(
                !continued(&w[0], &w[1]),
                "{} after {}",
                w[1].first_lip,
                w[0].last_lip
            );
        }
    }
}

#[test]
fn a_solve_with_explicit_starts_does_not_depend_on_the_solves_before_it() {
    let (p, u0, y0) = ([2.5, -0.4], [0.2, 0.1], [0.5, 0.0]);
    let mut fresh = projection_onto_a_box_with(true);
    let mut u_ref = u0;
    let reference = run(&mut fresh, &p, &mut u_ref, Some(&y0), Some(10.0));
    assert_eq!(reference.status.exit_status, ExitStatus::Converged);
    // After solves of several outer iterations (their last L, γ and pairs are in the cache).
    let mut opt = projection_onto_a_box_with(true);
    for q in [[3.0, -0.5], [-4.0, 2.0]] {
        let mut u = [0.0, 0.0];
        assert!(run(&mut opt, &q, &mut u, None, None).outers.len() > 1);
    }
    let mut u = u0;
    let again = run(&mut opt, &p, &mut u, Some(&y0), Some(10.0));
    assert_eq!(u, u_ref);
    assert_eq!(again.evaluations, reference.evaluations);
    assert_eq!(
        again.status.num_inner_iterations,
        reference.status.num_inner_iterations
    );
    assert_eq!(opt.multipliers(), fresh.multipliers());
}
