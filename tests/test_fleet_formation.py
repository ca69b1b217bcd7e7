"""The formation problem for n robots, obstacles and input-rate limits (issue 13 items 1-3), without a solver.

* The default configuration renders the crate it rendered before the fleet fields existed: a frozen copy of
  that builder (the two-robot code of formation.py at commit 3f29b9c, written out below) renders a crate,
  the current code another, and every file must be byte-identical.
* The layout, pack/unpack and the errors for bad values.
* Every constraint row against its formula evaluated by hand with numpy on a random point.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from atrgen.constraints import BallInf, RateLimitedBox, Rectangle
from atrgen.errors import ConfigError
from atrgen.formation import (
    FormationConfig,
    ParameterLayout,
    default_formation,
    formation_problem,
    formation_problem_with_rate_rows,
    input_bounds,
    obstacle_clearance_squared,
    pack_parameters,
    pair_distances_squared,
    parameter_length,
    rk4_step,
    unicycle_rhs,
    unpack_parameters,
)
from atrgen.ocp import OptimalControlProblem
from atrgen.problem import Problem
from atrgen.problems import formation_spec
from atrgen.render import render_crate
from atrgen.settings import BuildSettings

TRIANGLE = ((0.0, 0.0), (0.5, 0.0), (0.25, 0.433))

# -- the two-robot builder as it was (frozen: do not update it along with formation.py) -------------------


def _frozen_two_robot_problem(cfg: FormationConfig) -> Problem:
    nx, nu, n = 6, 4, cfg.N
    q = ca.diag(ca.DM(cfg.Q if cfg.Q is not None else (cfg.q,) * nx))
    qf = ca.diag(ca.DM(cfg.Qf if cfg.Qf is not None else (cfg.qf,) * nx))
    r = ca.diag(ca.DM(cfg.R if cfg.R is not None else (cfg.r,) * nu))
    uref_off = nx * (n + 1)

    def stage_cost(x: Any, u: Any, params: Any, i: int) -> Any:
        xt = x - params[nx * i : nx * (i + 1)]
        ut = u - params[uref_off + nu * i : uref_off + nu * (i + 1)]
        return 0.5 * (ca.bilin(q, xt, xt) + ca.bilin(r, ut, ut))

    def terminal_cost(x: Any, params: Any) -> Any:
        xt = x - params[nx * n : nx * (n + 1)]
        return 0.5 * ca.bilin(qf, xt, xt)

    def d2(x: Any) -> Any:
        return (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2

    discretisation = "exact_unicycle" if cfg.discretisation == "exact" else cfg.discretisation
    ocp = OptimalControlProblem(nx, nu, n, cfg.Ts, unicycle_rhs, discretisation, nx * (n + 1) + nu * n)
    b = (cfg.v_max, cfg.w_max, cfg.v_max, cfg.w_max)
    ocp = ocp.with_stage_cost(stage_cost).with_terminal_cost(terminal_cost)
    ocp = ocp.with_input_bounds(tuple(-v for v in b), b)
    lo, hi = (cfg.l - cfg.delta) ** 2, (cfg.l + cfg.delta) ** 2
    if cfg.distance_constraint == "alm":
        ocp = ocp.with_alm_constraint(lambda x, u, p, i: d2(x), Rectangle((lo,), (hi,)), range(1, n + 1))
        prob = ocp.to_problem()
        band = Rectangle((lo,) * n, (hi,) * n)
        return prob.with_aug_lagrangian_constraints(prob.f1, band, BallInf(cfg.band_penalty_weight))

    def penalty(x: Any, u: Any, p: Any, i: int) -> Any:
        dist2 = d2(x)
        return ca.vertcat(ca.fmax(0, dist2 - hi), ca.fmax(0, lo - dist2))

    return ocp.with_penalty_constraint(penalty, range(1, n + 1)).to_problem()


def _frozen_notes(cfg: FormationConfig) -> str:
    n = cfg.N
    band = (
        f"augmented Lagrangian on d^2, exact penalty {cfg.band_penalty_weight:g} where out of reach"
        if cfg.distance_constraint == "alm"
        else "penalty"
    )
    return (
        f"Two ATRs, state `[X1 Y1 phi1 X2 Y2 phi2]`, input `[v1 w1 v2 w2]`, horizon N = {n}, Ts = {cfg.Ts} s, "
        f"{cfg.discretisation} discretisation, distance l = {cfg.l} m ± {cfg.delta} m ({band}, stages 1..N).\n\n"
        f"- `u = [u_0 .. u_{n - 1}]`, 4 numbers per stage; |v| <= {cfg.v_max} m/s, |omega| <= {cfg.w_max} rad/s.\n"
        f"- `p = [x0 (6) | xref_0 .. xref_{n} (6 each) | uref_0 .. uref_{n - 1} (4 each)]`, {6 + 6 * (n + 1) + 4 * n} "
        "numbers."
    )


_OLD_FIELDS = "N Ts q qf r l delta v_max w_max discretisation Q Qf R distance_constraint band_penalty_weight".split()


def _render(problem: Problem, cfg: FormationConfig, description: str, manifest: dict[str, Any], notes: str) -> Any:
    return render_crate(
        problem,
        BuildSettings(name="atr_formation", out_dir=Path("unused")),
        cfg.solver,
        description=description,
        extra_manifest=manifest,
        notes=notes,
    )


@pytest.mark.parametrize(
    "overrides",
    [{}, {"distance_constraint": "penalty"}, {"discretisation": "exact", "N": 7, "l": 0.6, "Q": (1, 2, 3, 4, 5, 6)}],
    ids=["default", "penalty", "exact-N7"],
)
def test_two_robot_crates_are_byte_identical_to_the_frozen_builder(overrides: dict[str, Any]) -> None:
    cfg = FormationConfig(**overrides)
    spec = formation_spec(cfg)
    now = _render(spec.problem, cfg, spec.description, spec.extra_manifest, spec.notes)
    old_manifest = {"formation": {k: v for k, v in asdict(cfg).items() if k in _OLD_FIELDS}}
    frozen = _render(
        _frozen_two_robot_problem(cfg),
        cfg,
        "Two-ATR constant-distance NMPC (thesis approach C)",
        old_manifest,
        _frozen_notes(cfg),
    )
    assert sorted(now.files) == sorted(frozen.files)
    differ = [rel for rel in now.files if now.files[rel] != frozen.files[rel]]
    assert not differ, differ
    assert now.input_hash == frozen.input_hash


def test_a_fleet_crate_differs_from_the_default() -> None:
    """The comparison above can fail: a problem that is not the default renders other C and another manifest."""
    cfg = FormationConfig(a_max=2.0)
    spec = formation_spec(cfg)
    now = _render(spec.problem, cfg, spec.description, spec.extra_manifest, spec.notes)
    frozen = _render(_frozen_two_robot_problem(cfg), cfg, "x", {}, "")
    assert now.files["atrgen.json"] != frozen.files["atrgen.json"]
    assert any(now.files[rel] != frozen.files[rel] for rel in now.files if rel.endswith(".c"))


# -- layout ------------------------------------------------------------------------------------------


def test_layout_offsets_and_lengths() -> None:
    assert parameter_length(10) == 112 and FormationConfig().n_parameters == 112
    lay = ParameterLayout(10, robots=3, obstacles=2, input_rate=True)
    assert (lay.nx, lay.nu) == (9, 6)
    assert (lay.xref_offset, lay.uref_offset, lay.obstacles_offset, lay.u_prev_offset) == (9, 108, 168, 174)
    assert lay.length == 180 == parameter_length(10, 3, 2, True)
    assert parameter_length(10, robots=4, obstacles=1) == 12 + 12 * 11 + 8 * 10 + 3
    cfg = FormationConfig(robots=4, obstacles=1, alpha_max=3.0)
    assert (cfg.nx, cfg.nu, cfg.n_parameters) == (12, 8, parameter_length(10, 4, 1, True))
    assert formation_problem(cfg).n_p == cfg.n_parameters


def test_pack_unpack_round_trip_with_obstacles_and_u_prev() -> None:
    rng = np.random.default_rng(3)
    x0, xref, uref = rng.normal(size=9), rng.normal(size=(11, 9)), rng.normal(size=(10, 6))
    obs, u_prev = np.array([[1.0, 2.0, 0.3], [-1.0, 0.5, 0.2]]), rng.normal(size=6)
    cfg = FormationConfig(robots=3, formation=TRIANGLE, obstacles=2, a_max=1.0)
    p = cfg.pack_parameters(x0, xref, uref, obs, u_prev)
    np.testing.assert_array_equal(p, pack_parameters(x0, xref, uref, obs, u_prev))
    assert p.shape == (cfg.n_parameters,)
    back = cfg.unpack_parameters(p)
    for got, want in zip(back, (x0, xref, uref, obs, u_prev), strict=True):
        np.testing.assert_array_equal(got, want)
    same = unpack_parameters(p, 10, robots=3, obstacles=2, input_rate=True)
    np.testing.assert_array_equal(same.obstacles, obs)
    # without extras: the old three-tuple, and the two-robot layout is the old one
    x2, xr2, ur2 = rng.normal(size=6), rng.normal(size=(11, 6)), rng.normal(size=(10, 4))
    p2 = pack_parameters(x2, xr2, ur2)
    np.testing.assert_array_equal(p2, np.concatenate([x2, xr2.ravel(), ur2.ravel()]))
    parts = unpack_parameters(p2, 10)
    assert len(parts) == 3
    np.testing.assert_array_equal(parts[2], ur2)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: pack_parameters(np.zeros(7), np.zeros((11, 6)), np.zeros((10, 4))), r"x0: got shape \(7,\)"),
        (lambda: pack_parameters(np.zeros(9), np.zeros((11, 6)), np.zeros((10, 4))), r"xref: got shape \(11, 6\)"),
        (lambda: pack_parameters(np.zeros(9), np.zeros((11, 9)), np.zeros((10, 4))), r"uref: got shape \(10, 4\)"),
        (
            lambda: pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((10, 4)), [[0, 0]]),
            r"obstacles: got shape \(1, 2\), expected \(K, 3\)",
        ),
        (
            lambda: pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((10, 4)), [[0, 0, -1]]),
            "radius r >= 0",
        ),
        (
            lambda: pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((10, 4)), None, np.zeros(6)),
            r"u_prev: got shape \(6,\), expected \(4,\)",
        ),
        (
            lambda: FormationConfig(obstacles=1).pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((10, 4))),
            r"obstacles: got \(0, 3\), expected \(1, 3\)",
        ),
        (
            lambda: FormationConfig(a_max=1.0).pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((10, 4))),
            "u_prev: got None",
        ),
        (
            lambda: unpack_parameters(np.zeros(112), 10, robots=3),
            "p: got 112 values, expected 168 for N = 10, robots = 3",
        ),
        (lambda: ParameterLayout(10, robots=1), r"robots: got 1, expected an integer in \[2, 8\]"),
    ],
)
def test_bad_parameters_are_named(call: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        call()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"robots": 9}, r"FormationConfig.robots: got 9, expected an integer in \[2, 8\]"),
        ({"robots": True}, r"FormationConfig.robots: got True"),
        ({"robots": 3, "formation": [[0, 0], [1, 0]]}, "formation: got 2 positions, expected 3"),
        ({"formation": [[0, 0], [0.5]]}, r"formation\[1\]: got \[0.5\], expected \[x, y\]"),
        ({"formation": [[0, 0], [0.5, "a"]]}, r"formation\[1\]: got \[0.5, 'a'\], expected two finite numbers"),
        ({"formation": "square"}, "formation: got 'square', expected a list of 2"),
        ({"formation": [[0, 0], [0.004, 0]]}, "robots 1 and 2 are 0.004 m apart, expected more than delta"),
        ({"obstacles": 40}, r"FormationConfig.obstacles: got 40, expected an integer in \[0, 32\]"),
        ({"obstacle_margin": -0.1}, "obstacle_margin: got -0.1, expected a finite number >= 0"),
        ({"a_max": 0.0}, "a_max: got 0.0, expected a finite number > 0"),
        ({"alpha_max": float("inf")}, "alpha_max: got inf, expected a finite number > 0"),
        ({"robots": 3, "R": [1, 1, 1, 1]}, "FormationConfig.R: got 4 values, expected 6"),
    ],
)
def test_bad_fleet_fields_are_named(table: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        FormationConfig.from_dict(table)


def test_toml_round_trip_and_default_polygon(tmp_path: Path) -> None:
    path = tmp_path / "fleet.toml"
    path.write_text(
        "robots = 3\nformation = [[0.0, 0.0], [0.5, 0.0], [0.25, 0.433]]\nobstacles = 1\n"
        "obstacle_margin = 0.1\na_max = 2.0\n"
    )
    cfg = FormationConfig.from_toml(path)
    assert cfg.formation == TRIANGLE and cfg.obstacles == 1 and cfg.a_max == 2.0 and cfg.alpha_max is None
    again = FormationConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "solver"})
    assert again == cfg
    assert "robots" not in FormationConfig().to_dict() and "a_max" not in FormationConfig().to_dict()
    # no formation given: a regular polygon of side l
    for n in (3, 4, 6):
        pts = np.array(default_formation(n, 0.5))
        sides = np.linalg.norm(pts - np.roll(pts, -1, axis=0), axis=1)
        np.testing.assert_allclose(sides, 0.5, atol=1e-12)
    assert FormationConfig(robots=4).pair_distances[1] == pytest.approx(0.5 * math.sqrt(2))


# -- the constraint rows against numpy -------------------------------------------------------------------


def _rollout(cfg: FormationConfig, x0: np.ndarray, u: np.ndarray) -> list[np.ndarray]:
    xs = [x0]
    for k in range(cfg.N):
        xs.append(rk4_step(unicycle_rhs, xs[-1], u[k], cfg.Ts))
    return xs[1:]


@pytest.mark.parametrize("kind", ["alm", "penalty"])
def test_constraint_rows_match_their_formulas(kind: str) -> None:
    cfg = FormationConfig(
        N=6, robots=3, formation=TRIANGLE, obstacles=2, a_max=1.5, alpha_max=4.0, distance_constraint=kind
    )
    rng = np.random.default_rng(11)
    xref = np.tile(np.array([0, 0, 0, 0.5, 0, 0, 0.25, 0.433, 0]), (cfg.N + 1, 1))
    x0 = xref[0] + rng.normal(scale=0.01, size=9)
    obs = np.array([[0.45, 0.05, 0.1], [2.0, 2.0, 0.3]])
    u_prev = rng.normal(scale=0.3, size=6)
    p = cfg.pack_parameters(x0, xref, np.zeros((cfg.N, 6)), obs, u_prev)
    u = rng.normal(scale=0.3, size=(cfg.N, 6))
    prob = formation_problem_with_rate_rows(cfg)
    xs = _rollout(cfg, x0, u)
    d2 = np.concatenate([pair_distances_squared(x, cfg.pairs) for x in xs])
    clear = np.concatenate([obstacle_clearance_squared(x, obs, 3, cfg.obstacle_margin) for x in xs])
    prev = np.vstack([u_prev, u[:-1]])
    dv, dw = (u - prev)[:, 0::2], (u - prev)[:, 1::2]
    rate = np.column_stack([dv[:, 0], dw[:, 0], dv[:, 1], dw[:, 1], dv[:, 2], dw[:, 2]]).ravel()
    # the clearance by hand: robot i, obstacle k
    x1 = xs[0]
    assert clear[1] == pytest.approx(
        (x1[3] - 0.45) ** 2 + (x1[4] - 0.05) ** 2 - (0.1 + 0.05) ** 2, abs=1e-12
    )  # stage 1, obstacle 1, robot 2
    nominal = np.tile(cfg.pair_distances, cfg.N)
    bounds = np.tile([1.5 * cfg.Ts, 4.0 * cfg.Ts], 3 * cfg.N)
    if kind == "alm":
        fn = ca.Function("f1", [prob.u, prob.p], [prob.f1])
        got = np.asarray(fn(u.ravel(), p)).ravel()
        np.testing.assert_allclose(got, np.concatenate([d2, clear, rate]), atol=1e-12)
        assert isinstance(prob.c_set, Rectangle) and prob.c_set.xmin is not None and prob.c_set.xmax is not None
        lo, hi = np.array(prob.c_set.xmin), np.array(prob.c_set.xmax)
        np.testing.assert_allclose(lo, np.concatenate([(nominal - 0.005) ** 2, np.zeros(clear.size), -bounds]))
        np.testing.assert_allclose(hi, np.concatenate([(nominal + 0.005) ** 2, np.full(clear.size, np.inf), bounds]))
    else:
        fn = ca.Function("f2", [prob.u, prob.p], [prob.f2])
        got = np.asarray(fn(u.ravel(), p)).ravel()
        band = np.column_stack(
            [np.maximum(0, d2 - (nominal + 0.005) ** 2), np.maximum(0, (nominal - 0.005) ** 2 - d2)]
        ).ravel()
        want = np.concatenate(
            [band, np.maximum(0, -clear), np.maximum(0, rate - bounds), np.maximum(0, -rate - bounds)]
        )
        np.testing.assert_allclose(got, want, atol=1e-12)
    assert clear.min() < 0 and np.abs(rate).max() > bounds.max()  # some rows are violated: the test sees them
    # atrgen's own form: the same rows without the rate limits, which are in U
    own = formation_problem(cfg)
    rows = {"alm": (own.f1, prob.f1), "penalty": (own.f2, prob.f2)}[kind]
    n_rate = rate.size * (1 if kind == "alm" else 2)
    mine = ca.Function("own_rows", [own.u, own.p], [rows[0]])
    theirs = ca.Function("peer_rows", [prob.u, prob.p], [rows[1][: rows[1].numel() - n_rate]])
    np.testing.assert_array_equal(np.asarray(mine(u.ravel(), p)), np.asarray(theirs(u.ravel(), p)))
    box = input_bounds(cfg)
    assert own.u_set == RateLimitedBox(
        cfg.N, box.xmin, box.xmax, (1.5 * cfg.Ts, 4.0 * cfg.Ts) * 3, cfg.layout.u_prev_offset
    )
    assert prob.u_set == Rectangle(box.xmin * cfg.N, box.xmax * cfg.N)  # type: ignore[operator]
    if kind == "alm":
        assert own.c_set == Rectangle(prob.c_set.xmin[: -rate.size], prob.c_set.xmax[: -rate.size])  # type: ignore[index, union-attr]


def test_a_rate_limit_left_out_is_an_unlimited_channel() -> None:
    cfg = FormationConfig(N=3, robots=3, formation=TRIANGLE, alpha_max=5.0)
    u_set = formation_problem(cfg).u_set
    assert isinstance(u_set, RateLimitedBox)
    assert u_set.rate == (math.inf, 5.0 * cfg.Ts) * 3 and u_set.parameter_length() == cfg.n_parameters
    assert formation_problem(FormationConfig(N=3)).u_set == Rectangle((-1.0, -10.0) * 6, (1.0, 10.0) * 6)
