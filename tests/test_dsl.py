"""Unit tests of the problem description layer: every bad input is a ConfigError naming it. No cargo."""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
import pytest

from atrgen import constraints as C
from atrgen.casadi_codegen import build_functions, generate_c
from atrgen.errors import ConfigError
from atrgen.formation import (
    FormationConfig,
    ParameterLayout,
    distance_penalty,
    euler_step,
    exact_unicycle_step,
    formation_ocp,
    formation_problem,
    pack_parameters,
    parameter_length,
    rk4_step,
    unicycle_rhs,
    unpack_parameters,
)
from atrgen.ocp import OptimalControlProblem
from atrgen.problem import Problem
from atrgen.settings import BuildSettings, SolverSettings

_X = ca.SX.sym("x", 2)
_M = ca.MX.sym("m", 2)


def _uvp(n_u: int = 2, n_p: int = 1) -> tuple[ca.SX, ca.SX]:
    return ca.SX.sym("u", n_u), ca.SX.sym("p", n_p)


# -- Problem ------------------------------------------------------------------------------------


def test_problem_dimensions_and_immutability() -> None:
    u, p = _uvp(3, 2)
    base = Problem(u, p, ca.sumsqr(u - p[0]))
    with_u = base.with_constraints(C.Rectangle([-1] * 3, [1] * 3))
    full = with_u.with_penalty_constraints(u[0] * u[1]).with_aug_lagrangian_constraints(
        ca.vertcat(u[0] + u[1], u[2]), C.Rectangle([-1, -1], [1, 1])
    )
    assert base.dimensions.n_f2 == 0 and isinstance(base.u_set, C.NoConstraints)  # base unchanged
    assert full.dimensions == full.dimensions.__class__(3, 2, 2, 1)
    assert isinstance(full.y_set, C.BallInf)  # default multiplier set


@pytest.mark.parametrize(
    "args, match",
    [
        ((np.zeros(2), ca.SX.sym("p", 1), 0), r"^u: got ndarray, expected a CasADi SX or MX symbol"),
        ((ca.SX.sym("u", 2), [1.0], 0), r"^p: got list"),
        ((ca.SX.sym("u", 2, 2), ca.SX.sym("p", 1), 0), r"^u: got shape \(2, 2\), expected a column vector"),
        ((ca.SX.sym("u", 2) * 2, ca.SX.sym("p", 1), 0), r"^u: got an expression, expected purely symbolic"),
        ((ca.SX.sym("u", 0), ca.SX.sym("p", 1), 0), r"^u: got 0 decision variables"),
        ((ca.SX.sym("u", 2), ca.MX.sym("p", 1), 0), r"^p: got MX, expected SX like u"),
        ((_X, _X, 0), r"^u, p: got \[x_0, x_1\] and \[x_0, x_1\], expected distinct symbols"),
        ((ca.vertcat(_X, _X[0]), ca.SX.sym("p", 1), 0), r"^u, p: got .*, expected distinct symbols"),
        ((_X, ca.vertcat(ca.SX.sym("q"), _X[1]), 0), r"^u, p: got .*, expected distinct symbols"),
        ((_M, _M, 0), r"^u, p: got m and m, expected distinct symbols"),
    ],
)
def test_problem_rejects_bad_symbols(args: tuple, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Problem(*args)


def test_problem_rejects_bad_cost() -> None:
    u, p = _uvp()
    with pytest.raises(ConfigError, match=r"^cost: got shape \(2, 1\), expected a scalar"):
        Problem(u, p, u)
    with pytest.raises(ConfigError, match=r"^cost: got str, expected a CasADi expression"):
        Problem(u, p, "u**2")
    other = ca.SX.sym("z")
    with pytest.raises(ConfigError, match=r"^cost: got an expression that is not a function of \(u, p\) only"):
        Problem(u, p, u[0] + other)
    with pytest.raises(ConfigError, match=r"^cost: got a MX expression, expected SX"):
        Problem(u, p, ca.MX.sym("m"))


def test_problem_rejects_bad_constraints() -> None:
    u, p = _uvp()
    prob = Problem(u, p, ca.sumsqr(u))
    with pytest.raises(ConfigError, match=r"^U: Rectangle has dimension 3, expected 2"):
        prob.with_constraints(C.Rectangle([0, 0, 0], [1, 1, 1]))
    with pytest.raises(ConfigError, match=r"^U: got 'box', expected a set from atrgen.constraints"):
        prob.with_constraints("box")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^F2: got an empty expression"):
        prob.with_penalty_constraints(ca.SX(0, 1))
    with pytest.raises(ConfigError, match=r"^F2: got an expression that is not a function of \(u, p\)"):
        prob.with_penalty_constraints(ca.SX.sym("q"))
    with pytest.raises(ConfigError, match=r"^F1: got shape \(2, 2\), expected a vector"):
        prob.with_aug_lagrangian_constraints(u @ u.T, C.Zero())
    with pytest.raises(ConfigError, match=r"^C: Ball2 has dimension 3, expected 1"):
        prob.with_aug_lagrangian_constraints(u[0], C.Ball2(1.0, [0, 0, 0]))
    with pytest.raises(ConfigError, match=r"^C: got Sphere2, expected a convex set"):
        prob.with_aug_lagrangian_constraints(u, C.Sphere2(1.0))
    with pytest.raises(ConfigError, match=r"^C: got None, expected a set"):
        prob.with_aug_lagrangian_constraints(u, None)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^Y: BallInf has dimension 3, expected 2"):
        prob.with_aug_lagrangian_constraints(u, C.Zero(), C.BallInf(5.0, [0, 0, 0]))
    # Y must be compact and convex (the multipliers are projected onto it)
    for y in (
        C.NoConstraints(),
        C.Rectangle([-1.0, -1.0], [1.0, math.inf]),
        C.Rectangle([-1.0, -1.0], None),
        C.Halfspace([1.0, 0.0], 1.0),
        C.Sphere2(1.0),
        C.FiniteSet([[0.0, 0.0], [1.0, 1.0]]),
        C.CartesianProduct([1, 2], [C.BallInf(1.0), C.NoConstraints()]),
    ):
        with pytest.raises(ConfigError, match=r"^Y: got .*, expected a convex, bounded set"):
            prob.with_aug_lagrangian_constraints(u, C.Zero(), y)
    for y in (
        C.Rectangle([-1.0, -1.0], [1.0, 1.0]),
        C.Ball2(3.0),
        C.Ball1(1.0),
        C.Simplex(1.0),
        C.Zero(),
        C.CartesianProduct([1, 2], [C.BallInf(1.0), C.Rectangle([0.0], [2.0])]),
    ):
        assert prob.with_aug_lagrangian_constraints(u, C.Zero(), y).y_set == y


def test_problem_accepts_lists_and_mx() -> None:
    u, p = _uvp()
    prob = Problem(u, p, u[0] ** 2).with_penalty_constraints([u[0] - 1, u[1] * p])
    assert prob.n_f2 == 2
    um, pm = ca.MX.sym("u", 2), ca.MX.sym("p", 1)
    assert Problem(um, pm, ca.sumsqr(um) * pm).n_u == 2


# -- constraint sets ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: C.Rectangle(None, None), r"^Rectangle: got xmin=None and xmax=None"),
        (lambda: C.Rectangle([0, 1], [1]), r"^Rectangle.xmax: got 1 values, expected 2"),
        (lambda: C.Rectangle([2], [1]), r"^Rectangle.xmin\[0\]: got 2.0, expected <= xmax\[0\] = 1.0"),
        (lambda: C.Rectangle([math.inf], None), r"^Rectangle.xmin\[0\]: got inf"),
        (lambda: C.Rectangle(None, [-math.inf]), r"^Rectangle.xmax\[0\]: got -inf"),
        (lambda: C.Rectangle([math.nan], None), r"^Rectangle.xmin\[0\]: got nan, expected a finite number"),
        (lambda: C.Rectangle(["a"], None), r"^Rectangle.xmin\[0\]: got 'a', expected a number"),
        (lambda: C.Rectangle([], None), r"^Rectangle.xmin: got an empty sequence"),
        (lambda: C.Ball2(0.0), r"^Ball2.radius: got 0.0, expected a number > 0"),
        (lambda: C.Ball2(-1.0), r"^Ball2.radius: got -1.0, expected a number > 0"),
        (lambda: C.BallInf(math.inf), r"^BallInf.radius: got inf, expected a finite number"),
        (lambda: C.Ball1(1.0, "xy"), r"^Ball1.center: got 'xy', expected a sequence of numbers"),
        (lambda: C.Sphere2("r"), r"^Sphere2.radius: got 'r', expected a number"),
        (lambda: C.Halfspace([0, 0], 1.0), r"^Halfspace.normal: got \[0.0, 0.0\], expected a nonzero vector"),
        (lambda: C.Halfspace([1, 0], math.nan), r"^Halfspace.offset: got nan"),
        (lambda: C.Simplex(0.0), r"^Simplex.alpha: got 0.0, expected a number > 0"),
        (lambda: C.FiniteSet([]), r"^FiniteSet.points: got no points"),
        (lambda: C.FiniteSet([[0, 1], [1]]), r"^FiniteSet.points\[1\]: got 1 values, expected 2"),
        (lambda: C.SecondOrderCone(-2), r"^SecondOrderCone.alpha: got -2.0, expected a number > 0"),
        (
            lambda: C.AffineSpace([[1, 0], [2, 0]], [1, 2]),
            r"^AffineSpace.rows\[1\]: got a row that is \(nearly\) zero or a combination of the rows before it, "
            r"expected linearly independent",
        ),
        # the runtime's own Gram-Schmidt test (relative 1e-10), not a looser one: Rust would reject these
        (lambda: C.AffineSpace([[1, 0], [1, 1e-11]], [0, 0]), r"^AffineSpace.rows\[1\]: got a row that is"),
        (lambda: C.AffineSpace([[1e-300, 0]], [0]), r"^AffineSpace.rows\[0\]: got a row that is"),
        (
            lambda: C.Halfspace([1e-300, 0], 1.0),
            r"^Halfspace.normal: got \[1e-300, 0.0\], expected a vector whose "
            r"squared norm is a finite nonzero double \(got 0.0\)",
        ),
        (lambda: C.Halfspace([1e200], 1.0), r"^Halfspace.normal: got \[1e\+200\], .*\(got inf\)"),
        (lambda: C.AffineSpace([[1, 0]], [1, 2]), r"^AffineSpace.b: got 2 values, expected 1"),
        (lambda: C.AffineSpace([[1], [2], [3]], [1, 2, 3]), r"^AffineSpace.rows: got 3 rows of length 1"),
        (lambda: C.CartesianProduct((2, 1), (C.Zero(), C.Zero())), r"^CartesianProduct.segments\[1\]: got 1"),
        (lambda: C.CartesianProduct((2,), ()), r"^CartesianProduct.sets: got 0 sets, expected 1"),
        (lambda: C.CartesianProduct((2,), ("ball",)), r"^CartesianProduct.sets\[0\]: got 'ball'"),
        (lambda: C.CartesianProduct((2,), (C.Ball2(1, [0, 0, 0]),)), r"^CartesianProduct.sets\[0\]: Ball2 has"),
    ],
)
def test_sets_reject_bad_data(make, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        make()


def test_sets_render_rust_and_report_dimensions() -> None:
    rect = C.Rectangle([-1.0, -math.inf], [1.0, 0.5])
    assert rect.render_rust() == (
        "Box::new(atrgen_runtime::constraints::Rectangle::new("
        "Some(vec![-1.0_f64, f64::NEG_INFINITY]), Some(vec![1.0_f64, 0.5_f64]))?)"
    )
    assert rect.dimension() == 2 and rect.is_convex()
    prod = C.CartesianProduct((2, 5), (C.Ball2(1.0, [0.1, 0.2]), C.Zero()))
    assert prod.dimension() == 5
    assert prod.render_rust().startswith("Box::new(atrgen_runtime::constraints::CartesianProduct::new().add(2, ")
    assert C.FiniteSet([[0, 1], [1, 0]]).is_convex() is False
    assert C.Sphere2(1.0).dimension() is None and not C.Sphere2(1.0).is_convex()
    assert "1e-300_f64" in C.Ball2(1e-300).render_rust()
    # every set renders a boxed expression; none depends on a template testing its class
    for s in (
        C.NoConstraints(),
        C.Zero(),
        C.Ball1(2.0),
        C.BallInf(2.0, [1, 2]),
        C.Halfspace([1, 2], 3),
        C.Simplex(2.0),
        C.SecondOrderCone(1.0),
        C.AffineSpace([[1, 1]], [1]),
    ):
        assert s.render_rust().startswith("Box::new(atrgen_runtime::constraints::")


# -- settings -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("tolerance", 0.0, r"tolerance: got 0.0, expected a number in \(0.0, inf\)"),
        ("tolerance", -1e-3, r"tolerance: got -0.001"),
        ("tolerance", "1e-4", r"tolerance: got '1e-4', expected a number"),
        ("delta_tolerance", math.nan, r"delta_tolerance: got nan"),
        ("tolerance_update_factor", 1.5, r"tolerance_update_factor: got 1.5, expected a number in \(0.0, 1.0\]"),
        ("initial_penalty", 0, r"initial_penalty: got 0"),
        ("penalty_update_factor", 1.0, r"penalty_update_factor: got 1.0, expected a number in \(1.0, inf\)"),
        ("sufficient_decrease_coefficient", 1.0, r"sufficient_decrease_coefficient: got 1.0"),
        ("max_outer_iterations", 0, r"max_outer_iterations: got 0, expected an integer in \[1, 1000000\]"),
        ("max_inner_iterations", 2.5, r"max_inner_iterations: got 2.5, expected an integer"),
        ("max_duration", 0.0, r"max_duration: got 0.0, expected a number in \[1e-09, 1000000000.0\]"),
        ("max_duration", 1e-12, r"max_duration: got 1e-12, expected a number in \[1e-09, 1000000000.0\]"),
        ("lbfgs_memory", 0, r"lbfgs_memory: got 0, expected an integer in \[1, 1000\]"),
        ("lbfgs_memory", True, r"lbfgs_memory: got True"),
        ("gauss_newton", 1, r"gauss_newton: got 1, expected true or false"),
    ],
)
def test_solver_settings_ranges(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=r"^SolverSettings\." + match):
        SolverSettings(**{field: value})


def test_solver_settings_cross_checks_and_dict() -> None:
    with pytest.raises(ConfigError, match=r"^SolverSettings.initial_tolerance: got 1e-05, expected a number >= "):
        SolverSettings(tolerance=1e-4, initial_tolerance=1e-5)
    with pytest.raises(ConfigError, match=r"^solver: unknown key\(s\) 'tol'"):
        SolverSettings.from_dict({"tol": 1})
    s = SolverSettings.from_dict({"max_duration": 1, "lbfgs_memory": 5})
    assert s.max_duration == 1.0 and isinstance(s.max_duration, float) and s.lbfgs_memory == 5
    rust = dict(s.rust_fields())
    assert rust["max_duration"] == "std::time::Duration::from_secs_f64(1.0_f64)"
    assert rust["lbfgs_memory"] == "5_usize"


def test_solver_settings_match_the_rust_fields(repo_root) -> None:
    """Same names and defaults as `atrgen_runtime::Settings` (the Rust file is parsed, not imported)."""
    src = (repo_root / "solver_runtime" / "src" / "settings.rs").read_text()
    body = src[src.index("pub struct Settings {") :]
    body = body[: body.index("\n}")]
    rust_fields = [line.split(":")[0].strip()[4:] for line in body.splitlines() if line.strip().startswith("pub ")]
    py_fields = [name for name, _ in SolverSettings().rust_fields()]
    assert rust_fields[1:] == py_fields  # first "pub" line is the struct itself
    default_block = src[src.index("impl Default for Settings") :]
    for name, value in SolverSettings().to_dict().items():
        if name == "max_duration":
            assert "max_duration: Duration::from_secs(5)" in default_block and value == 5.0
        else:
            line = next(ln for ln in default_block.splitlines() if ln.strip().startswith(f"{name}:"))
            text = line.split(":")[1].strip().rstrip(",")
            assert (text == str(value).lower()) if isinstance(value, bool) else float(text) == value, name


@pytest.mark.parametrize(
    "name, match",
    [
        ("AtrFormation", r"got .AtrFormation., expected a lowercase snake_case Rust identifier"),
        ("1solver", r"got '1solver'"),
        ("my-solver", r"got 'my-solver'"),
        ("", r"got ''"),
        ("fn", r"got 'fn', expected a name that is not a Rust/Python keyword"),
        ("match", r"got .match., expected a name that is not a Rust/Python keyword"),
        ("std", r"got .std., expected a name that does not clash with a crate"),
        ("a" * 65, r"got 65 characters, expected at most 64"),
        (3, r"got 3"),
    ],
)
def test_build_settings_names(name: object, match: str) -> None:
    with pytest.raises(ConfigError, match=r"^BuildSettings.name: " + match):
        BuildSettings(name=name)  # type: ignore[arg-type]


def test_build_settings_other_fields() -> None:
    with pytest.raises(ConfigError, match=r"^BuildSettings.target: got 'x86 linux', expected a target triple"):
        BuildSettings(target="x86 linux")
    with pytest.raises(ConfigError, match=r"^BuildSettings.debug: got 'yes'"):
        BuildSettings(debug="yes")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^BuildSettings.out_dir: got 3, expected a path"):
        BuildSettings(out_dir=3)  # type: ignore[arg-type]
    b = BuildSettings(name="rosen", out_dir="x/y", target="aarch64-unknown-linux-gnu")
    assert b.server_binary_name == "rosen-server" and b.profile == "release"


# -- optimal-control layer ----------------------------------------------------------------------------


def _double_integrator() -> OptimalControlProblem:
    return OptimalControlProblem(2, 1, 5, 0.1, lambda x, u: ca.vertcat(x[1], u[0]), "rk4", 1)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"nx": 0}, r"^OptimalControlProblem.nx: got 0, expected an integer >= 1"),
        ({"horizon": 2.0}, r"^OptimalControlProblem.horizon: got 2.0"),
        ({"ts": 0.0}, r"^OptimalControlProblem.ts: got 0.0, expected a number > 0"),
        ({"n_params": -1}, r"^OptimalControlProblem.n_params: got -1"),
        ({"discretisation": "rk45"}, r"^OptimalControlProblem.discretisation: got 'rk45', expected one of"),
        ({"dynamics": None}, r"^OptimalControlProblem.dynamics: got None, expected a callable"),
    ],
)
def test_ocp_rejects_bad_fields(kwargs: dict, match: str) -> None:
    base = {"nx": 2, "nu": 1, "horizon": 5, "ts": 0.1, "dynamics": lambda x, u: x, "discretisation": "rk4"}
    base.update(kwargs)
    with pytest.raises(ConfigError, match=match):
        OptimalControlProblem(**base)


def test_ocp_lowering_matches_a_hand_rollout() -> None:
    ocp = (
        _double_integrator()
        .with_stage_cost(lambda x, u, prm, i: ca.sumsqr(x - prm[0]) + 0.1 * ca.sumsqr(u))
        .with_terminal_cost(lambda x, prm: 10 * ca.sumsqr(x))
        .with_input_bounds([-2.0], [2.0])
        .with_penalty_constraint(lambda x, u, prm, i: ca.fmax(0, x[0] - 1.0))
        .with_alm_constraint(lambda x, u, prm, i: u, C.Rectangle([-1.0], [1.0]), stages=range(0, 5))
    )
    prob = ocp.to_problem()
    assert prob.dimensions.__dict__ == {"n_u": 5, "n_p": 3, "n_f1": 5, "n_f2": 5}
    assert prob.u_set == C.Rectangle([-2.0] * 5, [2.0] * 5)
    assert isinstance(prob.c_set, C.CartesianProduct) and prob.c_set.segments == (1, 2, 3, 4, 5)
    # evaluate against a numpy rollout with RK4 (exact for this linear system up to rounding)
    rng = np.random.default_rng(3)
    u_val, p_val = rng.normal(size=5), np.array([0.3, -0.2, 0.5])
    f = ca.Function("f", [prob.u, prob.p], [prob.cost, prob.f2])
    x = p_val[:2].copy()
    cost = 0.0
    f2 = []
    for i in range(5):
        cost += np.sum((x - p_val[2]) ** 2) + 0.1 * u_val[i] ** 2
        x = rk4_step(lambda x, u: np.array([x[1], u[0]]), x, np.array([u_val[i]]), 0.1)
        f2.append(max(0.0, x[0] - 1.0))
    cost += 10 * np.sum(x**2)
    got_cost, got_f2 = f(u_val, p_val)
    assert float(got_cost) == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(np.array(got_f2).ravel(), f2, atol=1e-12)


def test_ocp_rejects_bad_builders() -> None:
    ocp = _double_integrator()
    with pytest.raises(ConfigError, match=r"^cost: got no stage or terminal cost"):
        ocp.to_problem()
    with pytest.raises(ConfigError, match=r"^input lower bound: got 2 values, expected nu = 1"):
        ocp.with_input_bounds([0, 0], None)
    with pytest.raises(ConfigError, match=r"^input upper bound: got shape \(4, 1\), expected \(5, 1\)"):
        ocp.with_input_bounds(None, np.zeros((4, 1)))
    with pytest.raises(ConfigError, match=r"^input lower bound\[0\]\[0\]: got 1.0, expected <= upper bound 0.0"):
        ocp.with_input_bounds([1.0], [0.0])
    with pytest.raises(ConfigError, match=r"^stages: got 6, expected an integer in \[0, 5\]"):
        ocp.with_penalty_constraint(lambda x, u, p, i: x, stages=[6])
    with pytest.raises(ConfigError, match=r"^stage_cost: got 3"):
        ocp.with_stage_cost(3)  # type: ignore[arg-type]
    bad_cost = ocp.with_stage_cost(lambda x, u, p, i: x)
    with pytest.raises(ConfigError, match=r"^stage_cost at stage 0: got shape \(2, 1\), expected a scalar"):
        bad_cost.to_problem()
    bad_step = OptimalControlProblem(2, 1, 3, 0.1, None, lambda x, u, ts: x[0]).with_terminal_cost(
        lambda x, p: ca.sumsqr(x)
    )
    with pytest.raises(ConfigError, match=r"^step at stage 0: got 1 values, expected nx = 2"):
        bad_step.to_problem()


# -- the formation problem --------------------------------------------------------------------------


def test_formation_dimensions_and_layout() -> None:
    prob = formation_problem()
    # default: the band as ALM constraints d_i^2 in one box, multipliers bounded by the exact-penalty weight
    assert (prob.n_u, prob.n_p, prob.n_f1, prob.n_f2) == (40, 112, 10, 0)
    assert prob.c_set == C.Rectangle([0.495**2] * 10, [0.505**2] * 10)
    assert prob.y_set == C.BallInf(1e5)
    assert FormationConfig().solver.exact_penalty
    thesis = formation_problem(distance_constraint="penalty")
    assert (thesis.n_f1, thesis.n_f2) == (0, 20)
    assert parameter_length(10) == 112
    assert prob.u_set == C.Rectangle([-1.0, -10.0, -1.0, -10.0] * 10, [1.0, 10.0, 1.0, 10.0] * 10)
    rng = np.random.default_rng(0)
    x0, xref, uref = rng.normal(size=6), rng.normal(size=(11, 6)), rng.normal(size=(10, 4))
    p = pack_parameters(x0, xref, uref)
    assert p.shape == (112,)
    np.testing.assert_array_equal(p[:6], x0)
    np.testing.assert_array_equal(p[6:12], xref[0])
    np.testing.assert_array_equal(p[72:76], uref[0])
    back = unpack_parameters(p, 10)
    for a, b in zip(back, (x0, xref, uref), strict=True):
        np.testing.assert_array_equal(a, b)


def test_formation_cost_matches_the_thesis_formula() -> None:
    """Cost (REFERENCE §2) evaluated by hand with numpy RK4 vs the generated expression."""
    cfg = FormationConfig(N=4, distance_constraint="penalty")
    prob = formation_problem(cfg)
    alm = formation_problem(cfg.with_overrides(distance_constraint="alm"))
    rng = np.random.default_rng(1)
    x0 = np.array([0.0, 0.0, 0.1, 0.05, 0.5, 0.0])
    xref = x0 + 0.01 * rng.normal(size=(5, 6))
    uref = 0.2 + 0.01 * rng.normal(size=(4, 4))
    u = 0.3 * rng.normal(size=(4, 4))
    x, cost, f2, f1 = x0.copy(), 0.0, [], []
    for i in range(4):
        xt, ut = x - xref[i], u[i] - uref[i]
        cost += 0.5 * (100 * xt @ xt + 0.1 * ut @ ut)
        x = rk4_step(unicycle_rhs, x, u[i], 0.01)
        d2 = (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2
        f2 += [max(0, d2 - 0.505**2), max(0, 0.495**2 - d2)]
        f1.append(d2)
    cost += 0.5 * 2000 * np.sum((x - xref[4]) ** 2)
    fn = ca.Function("f", [prob.u, prob.p], [prob.cost, prob.f2])
    got_cost, got_f2 = fn(u.reshape(-1), pack_parameters(x0, xref, uref))
    assert float(got_cost) == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(np.array(got_f2).ravel(), f2, atol=1e-15)
    alm_fn = ca.Function("g", [alm.u, alm.p], [alm.cost, alm.f1])
    alm_cost, got_f1 = alm_fn(u.reshape(-1), pack_parameters(x0, xref, uref))
    assert float(alm_cost) == pytest.approx(cost, rel=1e-12)
    np.testing.assert_allclose(np.array(got_f1).ravel(), f1, rtol=1e-13)


def test_exact_step_matches_eq_3_7_and_is_smooth_at_zero_turn() -> None:
    x = np.array([0.1, -0.2, 0.3])
    for w in (2.0, -0.7, 1e-2):
        v, ts = 0.5, 0.1
        got = exact_unicycle_step(x, np.array([v, w]), ts)
        want = [
            x[0] - v / w * np.sin(x[2]) + v / w * np.sin(x[2] + w * ts),
            x[1] + v / w * np.cos(x[2]) - v / w * np.cos(x[2] + w * ts),
            x[2] + w * ts,
        ]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # omega = 0: the straight-line (Euler) step, and finite derivatives
    np.testing.assert_allclose(
        exact_unicycle_step(x, np.array([0.5, 0.0]), 0.1), euler_step(unicycle_rhs, x, np.array([0.5, 0.0]), 0.1)
    )
    xs, us = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    jac = ca.Function("j", [xs, us], [ca.jacobian(exact_unicycle_step(xs, us, 0.1), us)])
    j0 = np.array(jac(x, [0.5, 0.0]))
    # d X+/d omega at omega = 0 is -v ts^2 sin(phi) / 2
    assert j0[0, 1] == pytest.approx(-0.5 * 0.01 * np.sin(0.3) / 2, rel=1e-12)
    assert np.isfinite(j0).all()
    # symbolic and numeric forms agree
    f = ca.Function("s", [xs, us], [exact_unicycle_step(xs, us, 0.1)])
    np.testing.assert_allclose(np.array(f(x, [0.4, 3.0])).ravel(), exact_unicycle_step(x, [0.4, 3.0], 0.1))


def test_distance_penalty_is_zero_inside_the_band() -> None:
    x = np.array([0, 0, 0, 0.5, 0, 0])
    assert distance_penalty(x, 0.5, 0.005).tolist() == [0.0, 0.0]
    far = distance_penalty(np.array([0, 0, 0, 0.6, 0, 0]), 0.5, 0.005)
    assert far[0] == pytest.approx(0.36 - 0.505**2) and far[1] == 0.0


@pytest.mark.parametrize(
    "data, match",
    [
        ({"N": 0}, r"^FormationConfig.N: got 0, expected an integer in \[1, 1000\]"),
        ({"Ts": -0.01}, r"^FormationConfig.Ts: got -0.01, expected a finite number > 0"),
        ({"q": -1}, r"^FormationConfig.q: got -1, expected a finite number >= 0"),
        ({"delta": 0.6}, r"^FormationConfig.delta: got 0.6, expected a number < l = 0.5"),
        ({"discretisation": "rk2"}, r"^FormationConfig.discretisation: got 'rk2', expected one of"),
        ({"Q": [1, 2]}, r"^FormationConfig.Q: got 2 values, expected 6"),
        ({"R": [1, 1, 1, -1]}, r"^FormationConfig.R\[3\]: got -1"),
        ({"horizon": 10}, r"^formation config: unknown key\(s\) 'horizon'"),
        ({"solver": {"tolerance": 0}}, r"^SolverSettings.tolerance: got 0"),
        ({"solver": {"tol": 1}}, r"^solver: unknown key\(s\) 'tol'"),
    ],
)
def test_formation_config_rejects(data: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        FormationConfig.from_dict(data)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: FormationConfig(N=1001), "FormationConfig.N: got 1001, expected an integer in [1, 1000]"),
        (lambda: FormationConfig(N=2.0), "FormationConfig.N: got 2.0, expected an integer in [1, 1000]"),
        (lambda: FormationConfig(robots=False), "FormationConfig.robots: got False, expected an integer in [2, 8]"),
        (lambda: FormationConfig(obstacles=-1), "FormationConfig.obstacles: got -1, expected an integer in [0, 32]"),
        (lambda: ParameterLayout(0), "N: got 0, expected an integer >= 1"),
        (lambda: ParameterLayout(10, robots=9), "robots: got 9, expected an integer in [2, 8]"),
        (lambda: ParameterLayout(10, obstacles=True), "obstacles: got True, expected an integer >= 0"),
        (lambda: ParameterLayout(10, obstacles=-1), "obstacles: got -1, expected an integer >= 0"),
    ],
)
def test_formation_and_layout_integers_are_named(make: Any, message: str) -> None:
    """FormationConfig's counts carry its prefix; a ParameterLayout's (built from function arguments) none."""
    with pytest.raises(ConfigError) as error:
        make()
    assert str(error.value) == message


def test_formation_config_toml_and_overrides(tmp_path) -> None:
    path = tmp_path / "atr.toml"
    path.write_text('N = 5\nTs = 0.05\ndiscretisation = "exact"\nR = [1, 1, 2, 2]\n[solver]\nlbfgs_memory = 7\n')
    cfg = FormationConfig.from_toml(path)
    assert cfg.N == 5 and cfg.Ts == 0.05 and cfg.r_diag == (1.0, 1.0, 2.0, 2.0) and cfg.solver.lbfgs_memory == 7
    assert formation_problem(cfg).n_p == parameter_length(5)
    assert formation_problem(N=3).n_u == 12
    with pytest.raises(ConfigError, match=r"^formation_problem: unknown key\(s\) 'horizon'"):
        formation_problem(horizon=3)
    (tmp_path / "bad.toml").write_text("N = = 3")
    with pytest.raises(ConfigError, match=r"^--config: '.*bad.toml' is not valid TOML"):
        FormationConfig.from_toml(tmp_path / "bad.toml")
    with pytest.raises(ConfigError, match=r"^--config: got '.*missing.toml', expected an existing TOML file"):
        FormationConfig.from_toml(tmp_path / "missing.toml")
    euler = formation_ocp(discretisation="euler", distance_constraint="penalty").to_problem()
    assert euler.n_f2 == 20
    # [solver] keys not given keep the formation's defaults; a bad distance_constraint is named
    assert cfg.solver.exact_penalty and cfg.solver.initial_penalty == 1000.0
    with pytest.raises(ConfigError, match=r"^FormationConfig.distance_constraint: got 'hard', expected one of"):
        FormationConfig(distance_constraint="hard")
    with pytest.raises(ConfigError, match=r"^FormationConfig.band_penalty_weight: got -1"):
        FormationConfig(band_penalty_weight=-1)
    with pytest.raises(ConfigError, match=r"^SolverSettings.exact_penalty: got 1, expected true or false"):
        SolverSettings(exact_penalty=1)


def test_band_margin_tightens_the_controllers_band_only() -> None:
    """band_margin (issue 15): the solver keeps d in l +- (delta - margin); delta, the object's band, is kept."""
    tight = FormationConfig(band_margin=0.002)
    assert tight.delta == 0.005 and tight.controller_delta == pytest.approx(0.003)
    band = formation_problem(tight).c_set
    np.testing.assert_allclose(band.xmin, [(0.5 - 0.003) ** 2] * 10, rtol=1e-15)
    np.testing.assert_allclose(band.xmax, [(0.5 + 0.003) ** 2] * 10, rtol=1e-15)
    default = formation_problem().c_set
    np.testing.assert_allclose(default.xmin, [0.495**2] * 10, rtol=1e-15)
    with pytest.raises(ConfigError, match=r"^FormationConfig.band_margin: got 0.005, expected a number < delta"):
        FormationConfig(band_margin=0.005)
    with pytest.raises(ConfigError, match=r"^FormationConfig.band_margin: got -0.001, expected a finite number >= 0"):
        FormationConfig(band_margin=-0.001)


def test_pack_parameters_checks_shapes() -> None:
    with pytest.raises(ConfigError, match=r"^x0: got shape \(5,\), expected \(6,\)"):
        pack_parameters(np.zeros(5), np.zeros((11, 6)), np.zeros((10, 4)))
    with pytest.raises(ConfigError, match=r"^uref: got shape \(9, 4\), expected \(10, 4\)"):
        pack_parameters(np.zeros(6), np.zeros((11, 6)), np.zeros((9, 4)))
    with pytest.raises(ConfigError, match=r"^p: got 111 values, expected 112 for N = 10"):
        unpack_parameters(np.zeros(111), 10)


# -- the CasADi functions -------------------------------------------------------------------------------


def test_cost_grad_is_the_gradient_of_the_weighted_lagrangian() -> None:
    """grad = ∇f + J_F1ᵀ w1 + J_F2ᵀ w2, checked against central finite differences."""
    u, p = _uvp(3, 1)
    prob = (
        Problem(u, p, (1 - u[0]) ** 2 + p * (u[1] - u[0] ** 2) ** 2 + u[2] ** 4)
        .with_penalty_constraints(ca.vertcat(u[0] * u[2], ca.sin(u[1])))
        .with_aug_lagrangian_constraints(u[0] + u[1] ** 2, C.Rectangle([-1.0], [1.0]))
    )
    cost_grad, constraints, _ = build_functions(prob, "t")
    uv, pv, w1, w2 = np.array([0.3, -0.4, 0.7]), np.array([10.0]), np.array([0.5]), np.array([2.0, -1.0])

    def lag(x: np.ndarray) -> float:
        f1, f2 = (np.array(a).ravel() for a in constraints(x, pv))
        return float(cost_grad(x, pv, w1, w2)[0]) + w1 @ f1 + w2 @ f2

    h = 1e-6
    fd = [(lag(uv + h * e) - lag(uv - h * e)) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(np.array(cost_grad(uv, pv, w1, w2)[1]).ravel(), fd, rtol=1e-7, atol=1e-7)
    assert cost_grad.name() == "t_cost_grad" and constraints.name() == "t_constraints"


def test_generated_c_is_deterministic_and_prefixed() -> None:
    prob = formation_problem(N=2)
    a, b = generate_c(prob, "alpha"), generate_c(prob, "alpha")
    assert a.c_source == b.c_source and a.header == b.header
    assert a.c_source.startswith("/* generated by atrgen ")
    assert "int alpha_cost_grad(" in a.header and "int alpha_constraints(" in a.header
    # CasADi's internal helpers are renamed to alpha__*, so another solver's helpers cannot clash
    assert "#define casadi_f0 CASADI_PREFIX(f0)" in a.c_source and "alpha__ ## ID" in a.c_source
    # no mutable file-scope state: every file-scope `static` is a const table or a function
    for line in a.c_source.splitlines():
        if line.startswith("static "):
            assert line.startswith(("static const ", "static int ", "static void ", "static casadi_real ")), line


def test_ocp_exact_unicycle_discretisation() -> None:
    """The OCP layer's built-in exact unicycle step equals a numpy rollout of (3.7) for one robot."""
    ocp = OptimalControlProblem(3, 2, 4, 0.2, None, "exact_unicycle").with_terminal_cost(lambda x, p: ca.sumsqr(x))
    prob = ocp.to_problem()
    u = np.array([0.5, 1.0, 0.4, -2.0, 0.3, 0.0, 0.2, 0.5])
    x = np.array([0.1, 0.2, 0.3])
    for i in range(4):
        v, w = u[2 * i], u[2 * i + 1]
        if w == 0.0:
            x = x + 0.2 * np.array([v * np.cos(x[2]), v * np.sin(x[2]), 0.0])
        else:
            x = x + np.array(
                [
                    v / w * (np.sin(x[2] + w * 0.2) - np.sin(x[2])),
                    v / w * (np.cos(x[2]) - np.cos(x[2] + w * 0.2)),
                    w * 0.2,
                ]
            )
    got = float(ca.Function("f", [prob.u, prob.p], [prob.cost])(u, [0.1, 0.2, 0.3]))
    assert got == pytest.approx(float(x @ x), rel=1e-12)
    with pytest.raises(ConfigError, match=r"'exact_unicycle' needs k stacked unicycles \(nx = 3k, nu = 2k\)"):
        OptimalControlProblem(4, 2, 3, 0.1, None, "exact_unicycle")


def test_the_dsl_is_importable_from_the_package() -> None:
    """`from atrgen import Problem, constraints` (and `*`) give the classes of their modules."""
    import subprocess
    import sys

    import atrgen
    from atrgen.ocp import OptimalControlProblem as Ocp

    assert atrgen.Problem is Problem and atrgen.OptimalControlProblem is Ocp and atrgen.constraints is C
    assert atrgen.SolverSettings is SolverSettings and atrgen.ConfigError is ConfigError
    namespace: dict[str, object] = {}
    exec("from atrgen import *", namespace)
    assert namespace["Problem"] is Problem and namespace["formation_problem"] is formation_problem
    with pytest.raises(AttributeError, match="no attribute 'Solver'"):
        atrgen.Solver  # noqa: B018
    # importing the package alone does not pull in CasADi (the CLI starts fast)
    code = "import sys, atrgen; print('casadi' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "False\n"
