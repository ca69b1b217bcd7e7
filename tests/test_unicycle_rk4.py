"""`UnicycleRk4`, the RK4 rollout of unicycles with sin/cos by angle addition, against `rk4_step`."""

from __future__ import annotations

import casadi as ca
import numpy as np

from atrgen.formation import formation_ocp
from atrgen.ocp import UnicycleRk4, rk4_step, unicycle_rhs


def test_symbolic_rollout_matches_plain_rk4_to_rounding() -> None:
    n, ts = 10, 0.01
    x0 = ca.SX.sym("x0", 6)
    u = ca.SX.sym("u", 4 * n)
    step = UnicycleRk4()
    xa, xb = x0, x0
    for i in range(n):
        xa = step(xa, u[4 * i : 4 * i + 4], ts)
        xb = rk4_step(unicycle_rhs, xb, u[4 * i : 4 * i + 4], ts)
    f = ca.Function("f", [x0, u], [xa, xb, ca.jacobian(xa, u), ca.jacobian(xb, u)])
    rng = np.random.default_rng(7)
    for _ in range(20):
        xv = rng.uniform(-4, 4, 6)
        uv = rng.uniform(-3, 3, 4 * n)
        a, b, ja, jb = (np.array(v) for v in f(xv, uv))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13)
        np.testing.assert_allclose(ja, jb, rtol=0, atol=1e-13)
    # One sin/cos pair per unicycle and step, plus the two initial headings (plain RK4: three per step).
    plain = ca.Function("g", [x0, u], [xb])
    plain_sins = sum(1 for k in range(plain.n_instructions()) if plain.instruction_id(k) == ca.OP_SIN)
    fast = ca.Function("h", [x0, u], [xa])
    fast_sins = sum(1 for k in range(fast.n_instructions()) if fast.instruction_id(k) == ca.OP_SIN)
    assert fast_sins == 2 * n + 2 and plain_sins >= 6 * n, (fast_sins, plain_sins)


def test_numeric_inputs_use_plain_rk4() -> None:
    x = np.array([0.1, -0.2, 0.3, 0.4, 0.5, -0.6])
    u = np.array([0.5, 0.2, -0.3, 0.1])
    np.testing.assert_array_equal(UnicycleRk4()(x, u, 0.01), rk4_step(unicycle_rhs, x, u, 0.01))


def test_the_formation_ocp_rolls_out_with_it() -> None:
    assert isinstance(formation_ocp().step_function(), UnicycleRk4)
    assert not isinstance(formation_ocp(discretisation="euler").step_function(), UnicycleRk4)
