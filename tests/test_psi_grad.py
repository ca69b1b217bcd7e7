"""The fused `NAME_psi_grad` (penalty only) and `NAME_alm_psi_grad` (box C, Y) against `constraints` + `cost_grad`."""

from __future__ import annotations

import casadi as ca
import numpy as np

from atrgen import constraints as C
from atrgen.casadi_codegen import build_alm_psi_grad, build_functions, build_psi_grad, generate_c
from atrgen.formation import FormationConfig, formation_problem
from atrgen.problem import Problem


def test_psi_grad_equals_the_two_call_evaluation_on_the_formation_problem() -> None:
    prob = formation_problem(N=4, distance_constraint="penalty")
    cost_grad, constraints, _ = build_functions(prob, "t")
    psi_grad = build_psi_grad(prob, "t")
    assert psi_grad is not None and psi_grad.name() == "t_psi_grad"
    rng = np.random.default_rng(3)
    for _ in range(5):
        u = rng.uniform(-1, 1, prob.n_u)
        p = rng.uniform(-1, 1, prob.n_p)
        c = float(rng.uniform(1, 1e4))
        _, f2 = (np.array(a).ravel() for a in constraints(u, p))
        f_ref, g_ref = (np.array(a).ravel() for a in cost_grad(u, p, np.zeros(0), c * f2))
        f, f2_fused, g = (np.array(a).ravel() for a in psi_grad(u, p, c))
        np.testing.assert_allclose(f, f_ref, rtol=1e-12)
        np.testing.assert_allclose(f2_fused, f2, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.abs(g_ref).max())


def test_psi_grad_only_for_penalty_only_problems() -> None:
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 1)
    base = Problem(u, p, ca.sumsqr(u - p))
    assert build_psi_grad(base, "t") is None  # no F2: cost_grad is already one call
    alm = base.with_aug_lagrangian_constraints(u[0] + u[1], C.Rectangle([-1.0], [1.0]))
    assert build_psi_grad(alm, "t") is None
    pen = base.with_penalty_constraints(u[0] * u[1])
    gen = generate_c(pen, "t")
    assert gen.psi_grad_work is not None and "int t_psi_grad(" in gen.header
    assert generate_c(alm, "t").psi_grad_work is None


def _alm_weights(f1: np.ndarray, y: np.ndarray, c1: np.ndarray, lo: float, hi: float, bound: float, soft: float):
    """The runtime's weights (AugmentedCost::penalty_terms): t = F1 + y/c1, w = c1 (t - clip(t)), clipped to Y."""
    t = f1 + y / c1
    w = c1 * (t - np.minimum(np.maximum(t, lo), hi))
    return np.clip(w, -bound, bound) if soft else w


def test_alm_psi_grad_equals_the_two_call_evaluation_on_the_formation_band() -> None:
    cfg = FormationConfig(N=4)
    prob = formation_problem(cfg)
    cost_grad, constraints, _ = build_functions(prob, "t")
    fused = build_alm_psi_grad(prob, "t")
    assert fused is not None and fused.name() == "t_alm_psi_grad"
    lo, hi = (cfg.l - cfg.delta) ** 2, (cfg.l + cfg.delta) ** 2
    rng = np.random.default_rng(5)
    for soft in (0.0, 1.0):
        for _ in range(4):
            u = rng.uniform(-1, 1, prob.n_u)
            p = rng.uniform(-1, 1, prob.n_p)
            # multipliers beyond the exact-penalty bound and penalties over six decades: some weights clipped
            y = rng.uniform(-2, 2, prob.n_f1) * cfg.band_penalty_weight
            c1 = 10 ** rng.uniform(0, 6, prob.n_f1)
            f1, _ = (np.array(a).ravel() for a in constraints(u, p))
            w1 = _alm_weights(f1, y, c1, lo, hi, cfg.band_penalty_weight, soft)
            f_ref, g_ref = (np.array(a).ravel() for a in cost_grad(u, p, w1, np.zeros(0)))
            f, f1_fused, f2_fused, g = (np.array(a).ravel() for a in fused(u, p, y, c1, 7.0, soft))
            np.testing.assert_allclose(f, f_ref, rtol=1e-12)
            np.testing.assert_allclose(f1_fused, f1, rtol=1e-12)
            assert f2_fused.size == 0
            np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.abs(g_ref).max())


def test_alm_psi_grad_only_for_box_sets() -> None:
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 1)
    base = Problem(u, p, ca.sumsqr(u - p))
    assert build_alm_psi_grad(base, "t") is None  # no F1
    box = base.with_aug_lagrangian_constraints(u[0] + u[1], C.Rectangle([-1.0], [1.0]))
    gen = generate_c(box, "t")
    assert gen.alm_psi_grad_work is not None and "int t_alm_psi_grad(" in gen.header
    ball = base.with_aug_lagrangian_constraints(u, C.Ball2(1.0), C.BallInf(10.0))
    assert build_alm_psi_grad(ball, "t") is None  # C is no box: its projection is not element-wise
    assert generate_c(ball, "t").alm_psi_grad_work is None


def test_cost_constraints_gives_the_values_of_the_gradient_evaluations() -> None:
    """`NAME_cost_constraints` is ψ's value without the adjoint: the same f, F1 and F2 as the other calls."""
    for prob in (formation_problem(N=4), formation_problem(N=4, distance_constraint="penalty")):
        cost_grad, constraints, cost_constraints = build_functions(prob, "t")
        assert cost_constraints.name() == "t_cost_constraints"
        rng = np.random.default_rng(11)
        for _ in range(5):
            u = rng.uniform(-1, 1, prob.n_u)
            p = rng.uniform(-1, 1, prob.n_p)
            f1, f2 = (np.array(a).ravel() for a in constraints(u, p))
            w1, w2 = rng.uniform(-1, 1, f1.size), rng.uniform(-1, 1, f2.size)
            f_ref = float(cost_grad(u, p, w1, w2)[0])
            f, f1_v, f2_v = (np.array(a).ravel() for a in cost_constraints(u, p))
            np.testing.assert_allclose(f, f_ref, rtol=1e-13)
            np.testing.assert_allclose(f1_v, f1, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(f2_v, f2, rtol=1e-13, atol=1e-15)
    gen = generate_c(formation_problem(N=2), "t")
    assert "int t_cost_constraints(" in gen.header and gen.cost_constraints_work.sz_res == 3
