"""`NAME_stage_model` (the Gauss–Newton direction's model) against the single-shooting problem it describes.

The reference is CasADi's own Jacobians of the lowered problem (rollout x(u), F1(u), F2(u)): the model's A_k,
B_k chained through the stages must give the same sensitivities, its row Jacobians the same ∇F1 / ∇F2, and its
cost Hessians, condensed, the Gauss–Newton Hessian Jᵀ blockdiag(Q, R) J of the weights in the config.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from atrgen import constraints as C
from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig, formation_problem
from atrgen.ocp import OptimalControlProblem, unicycle_rhs
from atrgen.problem import Problem
from atrgen.render import render_crate
from atrgen.settings import BuildSettings, SolverSettings
from atrgen.stage_model import build_stage_model, gauss_newton_unavailable


def _rollout(cfg: FormationConfig, prob: Problem) -> ca.SX:
    """The states x_1..x_N of the lowered problem's rollout, from its own step (the reference sensitivities)."""
    from atrgen.ocp import UnicycleRk4, exact_unicycle_step

    step = UnicycleRk4() if cfg.discretisation == "rk4" else exact_unicycle_step
    x = prob.p[: cfg.nx]
    xs = []
    for k in range(cfg.N):
        x = step(x, prob.u[cfg.nu * k : cfg.nu * (k + 1)], cfg.Ts)
        xs.append(x)
    return ca.vertcat(*xs)


def _sensitivities(a: np.ndarray, b: np.ndarray, n: int, nx: int, nu: int) -> np.ndarray:
    """dx_k/du (k = 1..N) chained from the model's A_k, B_k: (N nx) x (N nu)."""
    sens = np.zeros((n * nx, n * nu))
    prev = np.zeros((nx, n * nu))
    for k in range(n):
        ak = a[k * nx * nx : (k + 1) * nx * nx].reshape(nx, nx)
        bk = b[k * nx * nu : (k + 1) * nx * nu].reshape(nx, nu)
        cur = ak @ prev
        cur[:, k * nu : (k + 1) * nu] += bk
        sens[k * nx : (k + 1) * nx] = cur
        prev = cur
    return sens


def _row_jacobian(j: np.ndarray, stages: tuple[int, ...], sens: np.ndarray, n: int, nx: int, nu: int) -> np.ndarray:
    """∇F rows wrt u from the model's per-stage row gradients and the sensitivities."""
    out = np.zeros((len(stages), n * nu))
    for i, k in enumerate(stages):
        row = j[i * (nx + nu) : (i + 1) * (nx + nu)]
        if k >= 1:
            out[i] += row[:nx] @ sens[(k - 1) * nx : k * nx]
        if k < n:
            out[i, k * nu : (k + 1) * nu] += row[nx:]
    return out


CASES = [
    pytest.param({}, id="two robots, ALM band"),
    pytest.param({"distance_constraint": "penalty"}, id="two robots, penalty band"),
    pytest.param({"discretisation": "exact", "N": 6}, id="exact discretisation"),
    pytest.param(
        {"robots": 3, "obstacles": 1, "N": 5, "formation": [[0.0, 0.0], [0.5, 0.0], [0.25, 0.433]]},
        id="three robots, an obstacle",
    ),
]


@pytest.mark.parametrize("overrides", CASES)
def test_stage_model_matches_the_single_shooting_jacobians(overrides: dict[str, object]) -> None:
    cfg = FormationConfig().with_overrides(**overrides)
    prob = formation_problem(cfg)
    assert gauss_newton_unavailable(prob) is None
    model = build_stage_model(prob, "t")
    n, nx, nu = cfg.N, cfg.nx, cfg.nu
    x_of_u = ca.Function("x", [prob.u, prob.p], [ca.jacobian(_rollout(cfg, prob), prob.u)])
    f1_jac = ca.Function("j1", [prob.u, prob.p], [ca.jacobian(prob.f1_expr(), prob.u)])
    f2_jac = ca.Function("j2", [prob.u, prob.p], [ca.jacobian(prob.f2_expr(), prob.u)])
    f12 = ca.Function("f", [prob.u, prob.p], [prob.f1_expr(), prob.f2_expr()])
    q = np.diag(cfg.q_diag)
    qf = np.diag(cfg.qf_diag)
    r = np.diag(cfg.r_diag)
    st = prob.stages
    assert st is not None
    # The C code writes structural nonzeros only; the runtime reads every entry.
    assert all(model.sparsity_out(i).is_dense() for i in range(model.n_out()))
    rng = np.random.default_rng(11)
    for _ in range(3):
        u = rng.uniform(-0.5, 0.5, prob.n_u)
        p = rng.uniform(-1.0, 1.0, prob.n_p)
        a, b, mq, mr, ms, j1, j2, f1, f2 = (np.array(v, dtype=float).ravel() for v in model(u, p))
        sens = _sensitivities(a, b, n, nx, nu)
        np.testing.assert_allclose(sens, np.array(x_of_u(u, p)), rtol=1e-10, atol=1e-12)
        f1_ref, f2_ref = (np.array(v, dtype=float).ravel() for v in f12(u, p))
        np.testing.assert_allclose(f1, f1_ref, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(f2, f2_ref, rtol=1e-12, atol=1e-15)
        for j, stages, ref in ((j1, st.f1_stages, f1_jac), (j2, st.f2_stages, f2_jac)):
            expected = np.array(ref(u, p), dtype=float).reshape(len(stages), n * nu)
            got = _row_jacobian(j, stages, sens, n, nx, nu)
            scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
            np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10 * scale)
        # the cost Hessians: Q (stages 1..N-1), Qf (stage N), R, no cross term, for these quadratic costs
        for k in range(n):
            qk = mq[k * nx * nx : (k + 1) * nx * nx].reshape(nx, nx)
            np.testing.assert_allclose(qk, qf if k == n - 1 else q, rtol=1e-14)
            np.testing.assert_allclose(mr[k * nu * nu : (k + 1) * nu * nu].reshape(nu, nu), r, rtol=1e-14)
        np.testing.assert_array_equal(ms, 0.0)


def test_a_cross_term_and_a_stage_0_row_are_placed_on_their_stage() -> None:
    """A stage cost with u-x coupling and an input row at stage 0: S_k and J rows against the closed form."""
    ocp = OptimalControlProblem(3, 2, 3, 0.1, unicycle_rhs, "euler", 0)
    ocp = ocp.with_stage_cost(lambda x, u, params, i: 0.5 * ca.sumsqr(x) + (i + 1) * u[0] * x[1] + u[1] ** 2)
    ocp = ocp.with_penalty_constraint(lambda x, u, params, i: u[0] + 2 * x[0], stages=[0, 2])
    prob = ocp.to_problem()
    assert gauss_newton_unavailable(prob) is None
    st = prob.stages
    assert st is not None and st.f2_stages == (0, 2)
    _, _, q, r, s, _, j2, _, _ = (np.array(v, dtype=float).ravel() for v in build_stage_model(prob, "t")(0.3, 0.0))
    for k in range(3):
        s_k = s[k * 6 : (k + 1) * 6].reshape(2, 3)
        np.testing.assert_array_equal(s_k, [[0.0, k + 1.0, 0.0], [0.0, 0.0, 0.0]])
        np.testing.assert_array_equal(r[k * 4 : (k + 1) * 4].reshape(2, 2), [[0.0, 0.0], [0.0, 2.0]])
    # Q of x_1, x_2 from stages 1, 2; x_3 has no stage or terminal cost
    np.testing.assert_array_equal(q[:9].reshape(3, 3), np.eye(3))
    np.testing.assert_array_equal(q[18:], 0.0)
    np.testing.assert_array_equal(j2.reshape(2, 5), [[2.0, 0.0, 0.0, 1.0, 0.0], [2.0, 0.0, 0.0, 1.0, 0.0]])


def test_problems_without_a_usable_stage_structure_say_why() -> None:
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", 1)
    assert "not lowered from an OptimalControlProblem" in str(gauss_newton_unavailable(Problem(u, p, ca.sumsqr(u))))
    rated = formation_problem(a_max=3.0)
    assert "U is a RateLimitedBox" in str(gauss_newton_unavailable(rated))
    base = formation_problem()
    replaced = base.with_aug_lagrangian_constraints(
        base.u[:10] ** 2, C.Rectangle([0.0] * 10, [2.0] * 10), C.BallInf(radius=1.0)
    )
    assert "replaced after lowering" in str(gauss_newton_unavailable(replaced))
    with pytest.raises(ConfigError, match=r"SolverSettings\.gauss_newton: got true, expected false .*RateLimitedBox"):
        render_crate(rated, BuildSettings(name="t", out_dir=Path("unused")), SolverSettings(gauss_newton=True))


def test_the_stage_model_is_generated_only_when_asked_for() -> None:
    prob = formation_problem()
    plain = render_crate(prob, BuildSettings(name="t", out_dir=Path("unused")))
    # The Jacobians and Hessians are the costly part of lowering; a crate without the direction never derives them.
    assert prob.stages is not None and "matrices" not in vars(prob.stages)
    gn = render_crate(prob, BuildSettings(name="t", out_dir=Path("unused")), SolverSettings(gauss_newton=True))
    c_name = "c/t_functions.c"
    assert "t_stage_model" not in plain.files[c_name].decode()
    assert "t_stage_model" in gn.files[c_name].decode()
    lib = gn.files["src/lib.rs"].decode()
    assert "const F1_STAGES: [usize; NUM_F1] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10];" in lib
    assert "gauss_newton: true," in lib
