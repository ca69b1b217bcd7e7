"""The fused `NAME_psi_grad` of a penalty-only problem against `constraints` + `cost_grad`."""

from __future__ import annotations

import casadi as ca
import numpy as np

from atrgen import constraints as C
from atrgen.casadi_codegen import build_functions, build_psi_grad, generate_c
from atrgen.formation import formation_problem
from atrgen.problem import Problem


def test_psi_grad_equals_the_two_call_evaluation_on_the_formation_problem() -> None:
    prob = formation_problem(N=4, distance_constraint="penalty")
    cost_grad, constraints = build_functions(prob, "t")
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
