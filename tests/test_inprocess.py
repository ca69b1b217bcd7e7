"""The generated solver as a Python extension in this process (`atrgen build --python`, `atrgen.load_solver`).

The reference is the same crate's TCP server: the extension runs the server's session code, so every
answer -- results, error codes and messages, warm start -- must be the server's, bit for bit. The two-ATR
extension is built once per session (conftest `atr_formation_python`); the rebuild test builds a tiny
crate twice.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

import atrgen
from atrgen import constraints as C
from atrgen.client import SolverClient, SolveResult, SolverServer
from atrgen.errors import ConfigError, SolverError
from atrgen.formation import FormationConfig
from atrgen.sim.controllers import InProcessController, TcpController
from atrgen.sim.runner import simulate
from atrgen.sim.trajectories import thesis_case

pytestmark = pytest.mark.cargo

N_P, N_U = 112, 40  # the two-ATR problem with N = 10


@pytest.fixture(scope="module")
def server(atr_formation_python):
    with SolverServer(atr_formation_python) as srv:
        yield srv


@pytest.fixture
def solver(atr_formation_python):
    return atrgen.load_solver(atr_formation_python)


def parameters(count: int, seed: int = 1) -> np.ndarray:
    """`count` parameters of case-1 windows with a perturbed initial state (rows are contiguous)."""
    from atrgen.formation import pack_parameters

    traj = thesis_case(1)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(count):
        xref, uref = traj.window(k % traj.n_steps, 10)
        x0 = xref[0] + rng.normal(0.0, 0.003, 6)
        rows.append(pack_parameters(x0, xref, uref))
    return np.array(rows)


def same_result(a: SolveResult, b: SolveResult) -> bool:
    """Every field but the times, bit for bit."""
    return (
        a.solution.tobytes() == b.solution.tobytes()
        and a.lagrange_multipliers.tobytes() == b.lagrange_multipliers.tobytes()
        and (a.exit_status, a.num_outer_iterations, a.num_inner_iterations)
        == (b.exit_status, b.num_outer_iterations, b.num_inner_iterations)
        and np.array([a.cost, a.penalty, a.f2_norm, a.last_problem_norm_fpr, a.delta_y_norm_over_c]).tobytes()
        == np.array([b.cost, b.penalty, b.f2_norm, b.last_problem_norm_fpr, b.delta_y_norm_over_c]).tobytes()
    )


def test_three_hundred_solves_equal_the_tcp_servers_bit_for_bit(solver, server):
    """Warm-started sequences (the server's per connection, the object's own) and explicit initial values."""
    params = parameters(300)
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        for k, p in enumerate(params):
            if k % 50 == 49:  # now and then an explicit start instead of the warm one
                kwargs = {"initial_guess": np.full(N_U, 0.05), "initial_penalty": 7.5}
            else:
                kwargs = {}
            ours, theirs = solver.solve(p, **kwargs), client.solve(p, **kwargs)
            assert type(ours) is SolveResult
            assert same_result(ours, theirs), k
            assert ours.solve_time_ms > 0 and ours.round_trip_ms >= ours.solve_time_ms
    assert not ours.solution.flags.writeable and ours.solution.dtype == np.float64


def test_every_error_code_and_message_is_the_servers(solver, server, atr_formation_python):
    p = parameters(1)[0]
    cases = [
        ({"parameter": p[:-1]}, 3003),
        ({"parameter": p, "initial_guess": np.zeros(N_U + 1)}, 1600),
        ({"parameter": p, "initial_y": [0.0]}, 1700),
        ({"parameter": np.full(N_P, 1e300)}, 2000),
    ]
    # A bare SolverClient does not check lengths itself: the server answers.
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        for kwargs, code in cases:
            with pytest.raises(SolverError) as ours:
                solver.solve(**kwargs)
            with pytest.raises(SolverError) as theirs:
                client.solve(**kwargs)
            assert ours.value.code == theirs.value.code == code
            assert ours.value.message == theirs.value.message
    with pytest.raises(SolverError, match=r"^\[3003\] wrong length of parameter: provided 111, expected 112$"):
        solver.solve(p[:-1])
    # The faults left the object usable, and the aliases of the multipliers argument agree.
    # (the default formation has one ALM multiplier per distance-band constraint, #14)
    n_y = len(solver.solve(p).lagrange_multipliers)
    assert n_y > 0
    assert solver.solve(p, initial_lagrange_multipliers=np.zeros(n_y)).exit_status == "Converged"
    with pytest.raises(ConfigError, match="both given"):
        solver.solve(p, initial_y=[], initial_lagrange_multipliers=[])


def test_the_warm_start_is_kept_per_object_and_reset_forgets_it(atr_formation_python, server):
    params = parameters(40, seed=3)
    a, b = atrgen.load_solver(atr_formation_python), atrgen.load_solver(atr_formation_python)
    with SolverClient(server.host, server.port, timeout=10.0) as fresh:
        first = [fresh.solve(p) for p in params[:2]]
    # Object b's solves do not disturb a's warm start.
    for p in params:
        ra = a.solve(p)
        b.solve(params[0] * 0.99)
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        for p in params:
            rc = client.solve(p)
    assert same_result(ra, rc)
    # After reset the object starts as a new connection does.
    a.reset()
    assert same_result(a.solve(params[0]), first[0])
    assert same_result(a.solve(params[1]), first[1])
    # A failed solve does not become the warm start.
    with pytest.raises(SolverError):
        a.solve(np.full(N_P, 1e300))
    b.reset()
    b.solve(params[0])
    b.solve(params[1])
    assert same_result(a.solve(params[2]), b.solve(params[2]))


def test_arrays_lists_and_other_dtypes_give_the_same_answer(solver):
    def cold(parameter, initial_guess):  # no warm start carried between the compared solves
        solver.reset()
        return solver.solve(parameter, initial_guess=initial_guess)

    p = parameters(1, seed=5)[0]
    guess = np.linspace(-0.1, 0.1, N_U)
    reference = cold(p, guess)
    same_values = [
        (p.tolist(), guess.tolist()),  # lists
        (tuple(p), tuple(guess)),  # tuples
        (np.repeat(p, 2)[::2], np.repeat(guess, 3)[::3]),  # strided views: converted
    ]
    for parameter, initial_guess in same_values:
        assert same_result(cold(parameter, initial_guess), reference)
    # Other numeric dtypes convert as the TCP client converts them (to float64).
    g32 = guess.astype(np.float32)
    assert same_result(cold(p, g32), cold(p, g32.astype(np.float64)))
    ints = np.arange(N_P) % 3
    assert same_result(cold(ints, guess), cold(ints.astype(float), guess))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"parameter": np.zeros(N_P, dtype=bool)},
            r"(?s)^parameter = .*: expected a 1-D sequence of numbers, got booleans",
        ),
        ({"parameter": np.zeros(N_P, dtype=complex)}, r"(?s)^parameter = .*got complex numbers"),
        ({"parameter": ["a"] * N_P}, r"(?s)^parameter = .*got strings"),
        ({"parameter": np.zeros((2, 56))}, r"^parameter has shape \(2, 56\): expected a 1-D sequence"),
        ({"parameter": np.r_[np.zeros(3), np.nan, np.zeros(108)]}, r"^parameter\[3\] = nan: expected a finite number"),
        ({"parameter": [0.0] * 5 + [None] + [0.0] * 106}, r"^parameter\[5\] = None: expected a finite number"),
        (
            {"parameter": np.zeros(N_P), "initial_guess": np.r_[np.inf, np.zeros(39)]},
            r"^initial_guess\[0\] = inf: expected a finite number",
        ),
        (
            {"parameter": np.zeros(N_P), "initial_y": np.zeros(0, dtype=np.complex128)},
            r"(?s)^initial_y = .*got complex numbers",
        ),
        ({"parameter": np.zeros(N_P), "initial_penalty": 0.0}, r"^initial_penalty = 0.0: expected a positive finite"),
        ({"parameter": np.zeros(N_P), "initial_penalty": "7"}, r"^initial_penalty = '7': expected a positive finite"),
        ({"parameter": object()}, r"^parameter = <object object at .*: expected a 1-D sequence of numbers"),
    ],
)
def test_a_wrong_dtype_or_value_names_the_argument(solver, kwargs, message):
    with pytest.raises(ConfigError, match=message):
        solver.solve(**kwargs)


def test_one_object_shared_by_threads_gives_each_its_own_answer(solver):
    """Explicit starts make every solve independent of the order: each thread's answers must equal the
    sequential ones (the lock serialises the solves; the GIL is released while one runs)."""
    params = parameters(120, seed=7)
    guess = np.zeros(N_U)
    y0 = np.zeros(len(solver.solve(params[0]).lagrange_multipliers))  # the ALM multipliers' start too (#14)
    expected = [solver.solve(p, initial_guess=guess, initial_y=y0, initial_penalty=10.0) for p in params]
    got: dict[int, SolveResult] = {}
    errors: list[BaseException] = []

    def work(indices: range) -> None:
        try:
            for i in indices:
                got[i] = solver.solve(params[i], initial_guess=guess, initial_y=y0, initial_penalty=10.0)
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(range(t, len(params), 4),)) for t in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert all(same_result(got[i], expected[i]) for i in range(len(params)))


@pytest.mark.parametrize("case", [1, 2])
def test_the_closed_loop_in_process_is_bitwise_the_tcp_loop(atr_formation_python, server, case):
    cfg = FormationConfig()
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        tcp = simulate(thesis_case(case), TcpController(client, cfg), cfg, seed=3, noise=True)
    ours = simulate(
        thesis_case(case), InProcessController(atrgen.load_solver(atr_formation_python), cfg), cfg, seed=3, noise=True
    )
    assert ours.controller == "inprocess" and ours.reached_goal
    assert ours.steps == tcp.steps
    assert ours.inputs.tobytes() == tcp.inputs.tobytes()
    assert ours.states.tobytes() == tcp.states.tobytes()
    assert list(ours.iterations) == list(tcp.iterations) and ours.exit_status == tcp.exit_status


def test_load_solver_takes_a_module_a_file_or_a_directory(atr_formation_python):
    from atrgen.extension import extension_path
    from atrgen.inprocess import load_module, read_manifest

    module = load_module(atr_formation_python)
    manifest = read_manifest(atr_formation_python)
    path = extension_path(atr_formation_python, "atr_formation", manifest["crate_version"])
    assert Path(module.__file__) == path.resolve() and module.CRATE_VERSION == manifest["crate_version"]
    assert load_module(path) is module and load_module(module) is module
    assert atrgen.load_solver(module).dimensions == manifest["dimensions"]
    with pytest.raises(ConfigError, match="not a crate directory, an extension file or an importable module"):
        atrgen.load_solver("no_such_solver_module")
    with pytest.raises(ConfigError, match="no readable atrgen.json"):
        atrgen.load_solver(Path(atr_formation_python) / "src")
    with pytest.raises(ConfigError, match="not an atrgen solver extension"):
        atrgen.load_solver("json")


def tiny_problem(weight: float):
    import casadi as ca

    u, p = ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    cost = (u[0] - p[0]) ** 2 + weight * (u[1] - p[1]) ** 2
    return atrgen.Problem(u, p, cost).with_constraints(C.Rectangle([-1.0, -1.0], [1.0, 1.0]))


def test_a_rebuilt_module_is_picked_up_and_a_stale_one_is_refused(tmp_path, require_cargo):
    from atrgen.build import build_crate
    from atrgen.settings import BuildSettings

    crate = tmp_path / "tiny_py"
    settings = BuildSettings(name="tiny_py", out_dir=crate)
    build_crate(tiny_problem(1.0), settings, no_build=True)
    with pytest.raises(ConfigError, match=r"has no Python extension .*run `atrgen build --python`"):
        atrgen.load_solver(crate)
    first = build_crate(tiny_problem(1.0), settings, python=True)
    old = atrgen.load_solver(crate)
    assert old.solve([0.5, 2.0]).solution.tolist() == pytest.approx([0.5, 1.0], abs=1e-4)
    # New sources, not yet built into an extension: refused, with the fix.
    build_crate(tiny_problem(4.0), settings, no_build=True)
    with pytest.raises(ConfigError, match=r"is stale: .* run `atrgen build --python`"):
        atrgen.load_solver(crate)
    second = build_crate(tiny_problem(4.0), settings, python=True)
    assert second.extension != first.extension and second.extension.is_file()
    assert not first.extension.exists()  # the stale module is removed (the loaded copy stays mapped)
    new = atrgen.load_solver(crate)
    # Same process, both modules alive: each answers for its own problem (min (u0-p0)^2 + w (u1-p1)^2, box).
    p = [2.0, -0.25]
    assert old.solve(p).cost == pytest.approx(1.0, abs=1e-6)  # (1 - 2)^2
    assert new.solve(p).cost == pytest.approx(1.0, abs=1e-6)
    q = [0.0, 3.0]
    assert old.solve(q).cost == pytest.approx(4.0, abs=1e-5)  # 1 * (1 - 3)^2
    assert new.solve(q).cost == pytest.approx(16.0, abs=1e-5)  # 4 * (1 - 3)^2
    assert type(old).__module__ == type(new).__module__  # the same module name, two files


def test_cli_sim_in_process_next_to_tcp(atr_formation_python, server, tmp_path, monkeypatch):
    """`atrgen sim --controller inprocess` builds (here: finds up to date) the default crate's extension and
    gives the TCP controller's figures."""
    import json

    from click.testing import CliRunner

    from atrgen.cli import atrgen as cli

    (tmp_path / "generated").mkdir()
    (tmp_path / "generated" / "atr_formation").symlink_to(atr_formation_python)
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(
        cli,
        [
            "sim",
            "--case",
            "1",
            "--controller",
            "inprocess",
            "--controller",
            "tcp",
            "--server",
            f"{server.host}:{server.port}",
            "--out",
            "out",
        ],
    )
    assert res.exit_code == 0, res.output
    # Not asserted: "up to date". In a full run an earlier test can leave the session's crate with another
    # manifest, and sim then rebuilds it (seen once under CI=true); that sim uses a crate as built is
    # test_cli_progress's test. What matters here is the in-process run next to the TCP one.
    assert "atrgen inprocess" in res.output
    ours, theirs = (json.loads((tmp_path / "out" / name / "metrics.json").read_text()) for name in ("inprocess", "tcp"))
    for key in ("max_distance_error_m", "max_traj_error_m", "final_goal_error_m", "steps", "exit_status"):
        assert ours[key] == theirs[key], key
