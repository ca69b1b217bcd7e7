"""The distance band where it binds (issue 14): the default solver against IPOPT on generated instances.

`atrgen.bench.binding` makes starts a few mm off the formation with references moving at up to 0.3 m/s;
IPOPT (hard band, or least violation first where the band is out of reach) is the reference. Targets:
feasible -> Converged, band violated by <= 1e-5 m, cost within 1e-3 (relative) of IPOPT's; infeasible at the
first stages -> Converged on the soft problem, within 0.05 mm of the least violation at every stage, and back
in the band (<= 1e-5 m) at the last stage.
"""

from __future__ import annotations

import numpy as np
import pytest

from atrgen.bench.binding import (
    FEASIBLE_VIOLATION_TOLERANCE,
    IpoptReference,
    band_violation,
    generate_instances,
    judge,
)
from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig

COUNT = 240


@pytest.fixture(scope="module")
def references() -> tuple[list, list, IpoptReference]:
    cfg = FormationConfig()
    insts = generate_instances(cfg, COUNT, seed=7)
    ref = IpoptReference(cfg)
    return insts, [ref.solve(i.p) for i in insts], ref


def test_instances_bind_and_both_kinds_occur(references) -> None:
    insts, refs, ref = references
    feasible = [r for r in refs if r.feasible]
    infeasible = [r for r in refs if not r.feasible]
    assert len(feasible) >= 100 and len(infeasible) >= 40, (len(feasible), len(infeasible))
    # the band binds: every start is outside it or within 2.5 mm of its edge (1.5 mm + the jitter)
    assert all(abs(i.d0_error_m) > 0.0025 for i in insts)
    # unconstrained by the band, the plans of most instances would leave it (so it is really active)
    lo, hi = ref.problem.umin, ref.problem.umax
    leave = 0
    for inst in insts[:40]:
        u = np.clip(np.tile(inst.p[6 + 6 * 11 :][:4], 10), lo, hi)
        leave += ref.evaluate(u, inst.p)[2].max() > 0
    assert leave >= 20
    # IPOPT's least violation leaves the band at the first stages only and is back in it by the last
    for r in infeasible:
        assert r.violation[0] > 1e-6 and r.violation[-1] <= 1e-9


def test_band_violation_is_the_distance_outside_the_band() -> None:
    np.testing.assert_allclose(
        band_violation(np.array([0.5, 0.506, 0.49, 0.495]), 0.5, 0.005), [0.0, 0.001, 0.005, 0.0], atol=1e-15
    )
    with pytest.raises(ConfigError, match="count: got 0"):
        generate_instances(count=0)


@pytest.mark.cargo
@pytest.mark.parametrize("crate", ["atr_formation_crate", "atr_formation_gauss_newton_crate"])
def test_solver_holds_the_band_against_ipopt(references, crate: str, request: pytest.FixtureRequest) -> None:
    """The default solver (L-BFGS directions) and the same problem with `gauss_newton = true`."""
    from atrgen.client import SolverServer

    insts, refs, ref = references
    failures, times, edge_stages, other_basin = [], [], [], []
    with SolverServer(request.getfixturevalue(crate)) as server, server.client() as client:
        for inst, rs in zip(insts, refs, strict=True):
            u0 = np.tile(inst.p[6 + 6 * 11 :][:4], 10)  # a cold start: the reference inputs
            r = client.solve(inst.p, initial_guess=u0, initial_y=np.zeros(10), initial_penalty=1000.0)
            cost, _, viol = ref.evaluate(np.asarray(r.solution), inst.p)
            verdict = judge(rs, r.exit_status, cost, viol)
            times.append(r.solve_time_ms)
            if not verdict.ok:
                # The problem is not convex: a different local solution than IPOPT's from the same cold start
                # (typically forward instead of reverse at the first stage) is judged against IPOPT started
                # in its basin, i.e. from this solution; it must be that basin's solution to the tolerances.
                local = judge(ref.solve(inst.p, u0=np.asarray(r.solution)), r.exit_status, cost, viol)
                other_basin.append(inst.kind)
                if not local.ok:
                    failures.append((inst.kind, r.exit_status, verdict, local))
            # no bang-bang along the horizon: inputs at the box's edge only in the first stages, where the
            # least violation needs them (a unicycle moves sideways only by turning)
            plan = np.asarray(r.solution).reshape(10, 4)
            at_edge = np.any(np.abs(plan) >= 0.999 * np.array([1.0, 10.0, 1.0, 10.0]), axis=1)
            last_edge = int(np.nonzero(at_edge)[0].max()) + 1 if at_edge.any() else 0
            edge_stages.append(last_edge)
    assert not failures, failures[:5]
    assert len(other_basin) <= 0.03 * len(insts), other_basin
    assert max(edge_stages) <= 3, np.bincount(edge_stages)
    assert max(times) < 1000.0  # bounded well inside max_duration (5 s); the figures are in BENCHMARKS.md


@pytest.mark.cargo
def test_an_unreachable_start_converges_back_into_the_band(references, atr_formation_crate) -> None:
    """The issue's probe: side by side, robot 2 pushed 1 cm toward robot 1."""
    from atrgen.client import SolverServer
    from atrgen.formation import pack_parameters

    _, _, ref = references
    xref = np.array([[0.3 * 0.01 * i, 0.0, 0.0, 0.3 * 0.01 * i, -0.5, 0.0] for i in range(11)])
    uref = np.tile([0.3, 0.0, 0.3, 0.0], (10, 1))
    x0 = xref[0].copy()
    x0[4] += 0.01
    p = pack_parameters(x0, xref, uref)
    rs = ref.solve(p)
    assert not rs.feasible
    with SolverServer(atr_formation_crate) as server, server.client() as client:
        r = client.solve(p)
    cost, _, viol = ref.evaluate(np.asarray(r.solution), p)
    v = judge(rs, r.exit_status, cost, viol)
    assert v.ok, (r.exit_status, viol, rs.violation)
    assert viol[-1] <= FEASIBLE_VIOLATION_TOLERANCE and np.all(np.diff(viol) <= 1e-9)
    assert r.penalty < 1e12


@pytest.mark.cargo
def test_a_raised_penalty_does_not_carry_over_to_the_next_run(atr_formation_crate) -> None:
    """After the probe, whose unreachable stage raises the penalty far above the initial one, the next `Run`
    on the connection starts from the solver's initial penalty (the multipliers carry the band's state):
    the same answer, bit for bit, as that `Run` with `initial_penalty` given explicitly."""
    from atrgen.client import SolverServer
    from atrgen.formation import formation_solver_settings, pack_parameters

    initial = formation_solver_settings().initial_penalty
    xref = np.array([[0.3 * 0.01 * i, 0.0, 0.0, 0.3 * 0.01 * i, -0.5, 0.0] for i in range(11)])
    uref = np.tile([0.3, 0.0, 0.3, 0.0], (10, 1))
    pushed = xref[0].copy()
    pushed[4] += 0.01
    probe, benign = pack_parameters(pushed, xref, uref), pack_parameters(xref[0], xref, uref)
    with SolverServer(atr_formation_crate) as server:
        with server.client() as implicit, server.client() as explicit:
            raised = implicit.solve(probe)
            assert np.array_equal(explicit.solve(probe).solution, raised.solution)
            assert raised.penalty > 100 * initial
            a, b = implicit.solve(benign), explicit.solve(benign, initial_penalty=initial)
    assert np.array_equal(a.solution, b.solution) and a.num_inner_iterations == b.num_inner_iterations
    assert a.penalty == b.penalty and a.exit_status == "Converged"


def test_binding_workload_is_instances_then_the_thesis_start() -> None:
    from atrgen.bench.binding import BINDING_INSTANCES, THESIS_START_STEPS, binding_workload

    params, meta = binding_workload()
    assert params.shape == (BINDING_INSTANCES + THESIS_START_STEPS, 112) and meta["steps"] == params.shape[0]
    # the instances are the generator's for the seed; the closed loop starts on the thesis's start
    first = generate_instances(FormationConfig(), 3, seed=0)
    np.testing.assert_array_equal(params[:1], np.array([first[0].p]))
    np.testing.assert_allclose(params[BINDING_INSTANCES, 6:12], params[BINDING_INSTANCES, :6], atol=1e-12)
