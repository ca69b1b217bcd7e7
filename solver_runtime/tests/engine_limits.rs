//! PANOC's limit on the backtracking of its Lipschitz estimate when the cost overflows: at
//! most 80 doublings of L per iteration (`MAX_LIPSCHITZ_BACKTRACKS` in panoc/engine.rs), then
//! the non-finite cost is reported instead of halving γ on and on.

mod common;

use atrgen_runtime::constraints::NoConstraints;
use atrgen_runtime::{Optimizer, Settings, SolverError};
use common::Fns;

/// f(u) = u, defined on u ≥ 1 only (NaN below, as a square root or a logarithm outside its
/// domain would give). From u = 1 the gradient points out of the domain.
fn edge_of_domain(u: &[f64], _: &[f64], _: &[f64], _: &[f64], g: &mut [f64]) -> f64 {
    g[0] = 1.0;
    if u[0] >= 1.0 {
        u[0]
    } else {
        f64::NAN
    }
}

/// The finite-difference estimate of L at u = 1 is its floor 10⁻¹⁰ (the gradient is constant),
/// so γ₀ = 0.95·10¹⁰, and the k-th trial point ū = 1 − γ₀ 2⁻ᵏ lies below 1 for every k ≤ 80
/// (γ₀ 2⁻⁸⁰ ≈ 7.9·10⁻¹⁵ is still 70 ulps of 1). So the solve must stop with the non-finite cost
/// after exactly 2 + 81 evaluations: the start, the finite-difference point, the first trial
/// point and the 80 after each doubling of L. (Halving γ on, past the limit, would reach a
/// step that rounds to zero, ū = u, at k ≈ 88.)
#[test]
fn backtracking_on_an_overflowing_cost_stops_after_80_doublings() {
    let mut opt = Optimizer::new(
        Fns::unconstrained(1, 0, edge_of_domain),
        Box::new(NoConstraints::new()),
        None,
        Settings::default(),
    )
    .unwrap();
    let mut u = [1.0];
    let e = opt.solve(&[], &mut u, None, None).unwrap_err();
    assert_eq!(e, SolverError::NotFiniteComputation { what: "cost" });
    assert_eq!(opt.problem().evaluations, 2 + 81);
}
