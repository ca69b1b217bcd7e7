"""`RateLimitedBox`, the input box with rate limits (issue 13 item 5): its Python mirror's checks, and the
rendered crate's projection onto it against an active-set QP solver (qpOASES through CasADi) on the same set.

The crate solves min 1/2 ||u - y||^2 over U with y and the previous input in p: its solution is the projection
of y onto U (PANOC's fixed point u = P(u - gamma (u - y)) is P(y) for any step gamma > 0), computed by the
runtime's exact projection and met to the solver's tolerance (1e-11 here). Tolerance: 1e-8 per entry.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
import pytest

from atrgen.constraints import CartesianProduct, RateLimitedBox, Rectangle
from atrgen.errors import ConfigError
from atrgen.problem import Problem

STAGES, LO, HI, RATE = 6, (-1.0, -2.0, 0.0), (1.0, 2.0, 0.5), (0.15, 0.4, math.inf)
CHANNELS = len(LO)
N_U = STAGES * CHANNELS


def _projection_problem() -> Problem:
    u = ca.SX.sym("u", N_U)
    p = ca.SX.sym("p", N_U + CHANNELS)  # [y | prev]
    cost = 0.5 * ca.sumsqr(u - p[:N_U])
    return Problem(u, p, cost).with_constraints(RateLimitedBox(STAGES, LO, HI, RATE, N_U))


def _qp_reference() -> Any:
    """min 1/2 ||x - y||^2 with the box as bounds and every rate limit, the first against prev, as rows."""
    x = ca.SX.sym("x", N_U)
    p = ca.SX.sym("p", N_U + CHANNELS)
    rows, bounds = [], []
    for k in range(STAGES):
        for j in range(CHANNELS):
            if math.isfinite(RATE[j]):
                before = p[N_U + j] if k == 0 else x[(k - 1) * CHANNELS + j]
                rows.append(x[k * CHANNELS + j] - before)
                bounds.append(RATE[j])
    qp = {"x": x, "p": p, "f": 0.5 * ca.sumsqr(x - p[:N_U]), "g": ca.vertcat(*rows)}
    solver = ca.qpsol("rate_box_reference", "qpoases", qp, {"printLevel": "none", "error_on_fail": True})
    lbx, ubx = np.tile(LO, STAGES), np.tile(HI, STAGES)

    def solve(params: np.ndarray) -> np.ndarray:
        r = solver(p=params, lbx=lbx, ubx=ubx, lbg=-np.array(bounds), ubg=np.array(bounds))
        return np.asarray(r["x"], dtype=float).reshape(-1)

    return solve


def test_checks_name_the_field() -> None:
    cases: list[tuple[dict[str, Any], str]] = [
        ({"stages": 0}, r"RateLimitedBox.stages: got 0, expected an integer >= 1"),
        ({"stages": True}, r"RateLimitedBox.stages: got True"),
        ({"lo": (0.0, math.inf)}, r"RateLimitedBox.lo\[1\]: got inf, expected a finite number"),
        ({"hi": (1.0,)}, r"RateLimitedBox.hi: got 1 values, expected 2"),
        ({"hi": (1.0, -1.0)}, r"RateLimitedBox.lo\[1\]: got 0.0, expected <= hi\[1\] = -1.0"),
        ({"rate": (0.1, -0.5)}, r"RateLimitedBox.rate\[1\]: got -0.5, expected a number >= 0"),
        ({"rate": (0.1, math.nan)}, r"RateLimitedBox.rate\[1\]: got nan, expected a finite number"),
        ({"prev_offset": -1}, r"RateLimitedBox.prev_offset: got -1, expected an integer >= 0 or None"),
    ]
    for change, message in cases:
        args: dict[str, Any] = {"stages": 2, "lo": (0.0, 0.0), "hi": (1.0, 1.0), "rate": (0.1, math.inf)}
        args.update(change)
        with pytest.raises(ConfigError, match=message):
            RateLimitedBox(**args)
    ok = RateLimitedBox(2, (0.0, 0.0), (1.0, 1.0), (0.1, math.inf), 7)
    assert ok.dimension() == 4 and ok.parameter_length() == 9 and ok.is_convex() and ok.is_bounded()
    assert "RateLimitedBox::new(2, vec![0.0_f64, 0.0_f64], vec![1.0_f64, 1.0_f64], vec![0.1_f64, f64::INFINITY]" in (
        ok.render_rust()
    )
    assert CartesianProduct((4, 5), (ok, Rectangle((0.0,), (1.0,)))).parameter_length() == 9
    assert RateLimitedBox(1, (0.0,), (1.0,), (0.1,)).parameter_length() == 0


def test_a_problem_refuses_a_set_that_reads_beyond_p() -> None:
    u, p = ca.SX.sym("u", 4), ca.SX.sym("p", 3)
    base = Problem(u, p, ca.sumsqr(u))
    with pytest.raises(ConfigError, match=r"U: RateLimitedBox reads p\[\.\.4\] .* expected at most n_p = 3"):
        base.with_constraints(RateLimitedBox(2, (0.0, 0.0), (1.0, 1.0), (0.1, 0.1), 2))
    assert base.with_constraints(RateLimitedBox(2, (0.0, 0.0), (1.0, 1.0), (0.1, 0.1), 1)).n_p == 3


@pytest.mark.cargo
def test_the_crates_projection_matches_an_active_set_qp(
    tmp_path_factory: pytest.TempPathFactory, require_cargo: str
) -> None:
    from atrgen.build import build_crate
    from atrgen.client import SolverServer
    from atrgen.settings import BuildSettings, SolverSettings

    out = tmp_path_factory.mktemp("ratebox") / "rate_box_projection"
    settings = SolverSettings(tolerance=1e-11, initial_tolerance=1e-11, max_inner_iterations=5000)
    result = build_crate(_projection_problem(), BuildSettings(name="rate_box_projection", out_dir=out), settings)
    assert result.binary is not None and result.binary.is_file()
    reference = _qp_reference()
    rng = np.random.default_rng(13)
    worst, active = 0.0, 0
    with SolverServer(out) as server, server.client() as client:
        for k in range(60):
            y = rng.uniform(-3.0, 3.0, N_U)
            # previous inputs inside and outside the box (the set clamps them into it first)
            prev = rng.uniform(np.array(LO) - 0.5, np.array(HI) + 0.5)
            params = np.concatenate([y, prev])
            r = client.solve(params, initial_guess=np.zeros(N_U))
            assert r.exit_status == "Converged", (k, r.exit_status)
            want = reference(np.concatenate([y, np.clip(prev, LO, HI)]))
            got = np.asarray(r.solution)
            worst = max(worst, float(np.abs(got - want).max()))
            assert np.abs(got - want).max() <= 1e-8, (k, got, want)
            steps = np.abs(np.diff(np.vstack([np.clip(prev, LO, HI), got.reshape(STAGES, CHANNELS)]), axis=0))
            active += int(np.sum(np.isclose(steps[:, :2], RATE[:2], atol=1e-9)))
    assert active > 60, active  # the rate limits bind in many of the points: the comparison sees them
    assert worst <= 1e-8
