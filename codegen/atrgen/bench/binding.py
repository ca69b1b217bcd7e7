"""Instances of the two-ATR problem on which the distance band binds, and IPOPT's answers to them.

An instance is one solver parameter vector p = [x0 | xref_0..N | uref_0..N-1]: a rigid-formation reference
(the two robots l apart, side by side, in line or at an angle, moving at up to 0.3 m/s on a straight or
gently curved path) and a start x0 a few millimetres off it, as after a wheel slip or a camera glitch.

* feasible: |d0 - l| a little under or over delta, so the band is active but reachable at stage 1;
* infeasible at the first stages: the robots side by side and |d0 - l| several mm beyond delta. A unicycle
  moves sideways only by turning, so the band cannot be reached at stage 1 (it can a few stages later).

The reference (`IpoptReference`) is IPOPT through CasADi on the same cost and rollout with the band as
HARD constraints. Where that fails, the least achievable violation is found first (min sum_i s_i with
|d_i - l| <= delta + s_i, s_i >= 0) and the cost is then minimised with the violation held at that least
value (the lexicographic answer a solver that must not drop the object should approach).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from atrgen.errors import ConfigError

__all__ = ["BindingInstance", "generate_instances", "IpoptReference", "band_violation", "Verdict", "judge"]

#: The largest reference speed of a generated instance [m/s].
MAX_REFERENCE_SPEED = 0.3
#: IPOPT's options for the references of the binding and fleet instances: tolerances far below the judged ones.
TIGHT_IPOPT: dict[str, Any] = {
    "print_time": False,
    "ipopt": {
        "print_level": 0,
        "tol": 1e-12,
        "acceptable_tol": 1e-10,
        "constr_viol_tol": 1e-10,
        "max_iter": 3000,
        "sb": "yes",
    },
}


@dataclass(frozen=True)
class BindingInstance:
    """One parameter vector and how it was made."""

    p: np.ndarray
    kind: str  # "feasible" | "infeasible" (as generated; IPOPT decides)
    d0_error_m: float  # d0 - l of the start
    formation_angle: float  # angle between the heading and the line robot 1 -> robot 2 [rad]
    speed: float  # reference speed of the formation's centre [m/s]


def _reference(
    cfg: Any, rng: np.random.Generator, angle: float, speed: float, turn_rate: float
) -> tuple[np.ndarray, np.ndarray]:
    """xref (N+1, 6), uref (N, 4) of a rigid formation whose centre moves on an arc."""
    n, ts, l = cfg.N, cfg.Ts, cfg.l  # noqa: E741
    x, y, th = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)
    xref = np.empty((n + 1, 6))
    uref = np.empty((n, 4))
    for i in range(n + 1):
        # robot offsets from the centre, in the body frame: +-l/2 along the formation line
        c, s = math.cos(th + angle), math.sin(th + angle)
        xref[i] = [x - l / 2 * c, y - l / 2 * s, th, x + l / 2 * c, y + l / 2 * s, th]
        if i < n:
            # a rigid body turning at turn_rate: each robot's speed is the centre's plus w x r along the heading
            along = -l / 2 * math.sin(angle) * turn_rate
            uref[i] = [speed - along, turn_rate, speed + along, turn_rate]
            x += speed * ts * math.cos(th + turn_rate * ts / 2)
            y += speed * ts * math.sin(th + turn_rate * ts / 2)
            th += turn_rate * ts
    return xref, uref


def generate_instances(
    config: Any = None, count: int = 200, seed: int = 0, infeasible_share: float = 0.3
) -> list[BindingInstance]:
    """`count` binding instances, about `infeasible_share` of them infeasible at the first stages."""
    from atrgen.formation import FormationConfig, pack_parameters

    cfg = config or FormationConfig()
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"count: got {count!r}, expected an integer >= 1")
    if not 0.0 <= infeasible_share <= 1.0:
        raise ConfigError(f"infeasible_share: got {infeasible_share!r}, expected a number in [0, 1]")
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        infeasible = rng.uniform() < infeasible_share
        if infeasible:
            angle = math.pi / 2 + rng.uniform(-0.15, 0.15)  # side by side: the band needs sideways motion
            magnitude = cfg.delta + rng.uniform(0.0015, 0.008)
        else:
            angle = rng.choice([math.pi / 2, 0.0, rng.uniform(0, math.pi)])
            magnitude = cfg.delta + rng.uniform(-0.0015, 0.0012)
        sign = rng.choice([-1.0, 1.0])
        speed = rng.uniform(0.0, MAX_REFERENCE_SPEED)
        turn = rng.choice([0.0, rng.uniform(-0.5, 0.5)])
        xref, uref = _reference(cfg, rng, float(angle), float(speed), float(turn))
        x0 = xref[0].copy()
        # move robot 2 along the formation line by the error, then jitter both robots by a little more
        c, s = math.cos(xref[0, 2] + angle), math.sin(xref[0, 2] + angle)
        x0[3] += sign * magnitude * c
        x0[4] += sign * magnitude * s
        x0[[0, 1, 3, 4]] += rng.normal(0.0, 0.0003, 4)
        x0[[2, 5]] += rng.normal(0.0, 0.01, 2)
        d0 = math.hypot(x0[0] - x0[3], x0[1] - x0[4])
        out.append(
            BindingInstance(
                pack_parameters(x0, xref, uref),
                "infeasible" if infeasible else "feasible",
                d0 - cfg.l,
                float(angle),
                float(speed),
            )
        )
        del k
    return out


def band_violation(distances: np.ndarray, l: float, delta: float) -> np.ndarray:  # noqa: E741
    """Per stage: how far d_i is outside [l - delta, l + delta] [m] (0 inside)."""
    return np.maximum(0.0, np.abs(np.asarray(distances, dtype=float) - l) - delta)


@dataclass(frozen=True)
class ReferenceSolution:
    """IPOPT's answer to one instance."""

    u: np.ndarray
    cost: float
    distances: np.ndarray  # d_1..d_N
    violation: np.ndarray  # per stage [m]
    feasible: bool  # the band holds at every stage (hard constraints solved)


class IpoptReference:
    """IPOPT on the formation problem with the hard band, and the least-violation fallback."""

    def __init__(self, config: Any = None) -> None:
        from atrgen.bench.formulation import from_formation
        from atrgen.formation import FormationConfig

        self.config = cfg = config or FormationConfig()
        bp = from_formation(cfg.with_overrides(distance_constraint="penalty"))
        self.problem = bp
        n = cfg.N
        u, p = bp.u, bp.p
        opts = TIGHT_IPOPT
        self._hard = ca.nlpsol("band_hard", "ipopt", {"x": u, "p": p, "f": bp.cost, "g": bp.dist_sq}, opts)
        d = ca.sqrt(bp.dist_sq)
        s = ca.SX.sym("s", n)
        w = ca.vertcat(u, s)
        # |d_i - l| <= delta + s_i as two rows: d_i - l - s_i <= delta and d_i - l + s_i >= -delta
        g_slack = ca.vertcat(d - cfg.l - s, d - cfg.l + s)
        self._phase1 = ca.nlpsol("band_least_violation", "ipopt", {"x": w, "p": p, "f": ca.sum1(s), "g": g_slack}, opts)
        self._phase2 = ca.nlpsol(
            "band_least_violation_cost",
            "ipopt",
            {"x": w, "p": p, "f": bp.cost, "g": ca.vertcat(g_slack, ca.sum1(s))},
            opts,
        )
        self._metrics = bp.metrics_function()
        self.n = n

    def _box(self, with_slack: bool) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.problem.umin, self.problem.umax
        if with_slack:
            lo = np.concatenate([lo, np.zeros(self.n)])
            hi = np.concatenate([hi, np.full(self.n, np.inf)])
        return lo, hi

    def evaluate(self, u: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(cost, d_1..d_N, violation per stage) of the inputs u."""
        cost, d = self._metrics(np.asarray(u, dtype=float)[: 4 * self.n], p)
        dist = np.asarray(d, dtype=float).reshape(-1)
        return float(cost), dist, band_violation(dist, self.config.l, self.config.delta)

    def solve(self, p: np.ndarray, u0: np.ndarray | None = None) -> ReferenceSolution:
        """The hard-band solution when IPOPT finds one, else the least-violation solution.

        IPOPT starts from `u0` (default: the first reference input at every stage, a cold start). The problem
        is not convex: started from another solver's answer it finds the local solution of that basin.
        """
        cfg = self.config
        lo, hi = self._box(False)
        glo, ghi = self.problem.g_bounds
        if u0 is None:
            u0 = np.tile(p[6 + 6 * (cfg.N + 1) :][:4], cfg.N)
        u0 = np.asarray(u0, dtype=float)[: 4 * cfg.N]
        r = self._hard(x0=np.clip(u0, lo, hi), p=p, lbx=lo, ubx=hi, lbg=glo, ubg=ghi)
        u = np.asarray(r["x"], dtype=float).reshape(-1)
        cost, dist, viol = self.evaluate(u, p)
        if self._hard.stats()["success"] and viol.max() <= 1e-9:
            return ReferenceSolution(u, cost, dist, viol, True)
        n = cfg.N
        wlo, whi = self._box(True)
        w0 = np.concatenate([np.clip(u0, lo, hi), np.full(n, 0.02)])
        g1lo = np.concatenate([np.full(n, -np.inf), np.full(n, -cfg.delta)])
        g1hi = np.concatenate([np.full(n, cfg.delta), np.full(n, np.inf)])
        r1 = self._phase1(x0=w0, p=p, lbx=wlo, ubx=whi, lbg=g1lo, ubg=g1hi)
        least = float(r1["f"])
        r2 = self._phase2(
            x0=r1["x"], p=p, lbx=wlo, ubx=whi, lbg=np.append(g1lo, 0.0), ubg=np.append(g1hi, least + 1e-9)
        )
        u = np.asarray(r2["x"], dtype=float).reshape(-1)[: 4 * n]
        cost, dist, viol = self.evaluate(u, p)
        if not self._phase2.stats()["success"] or viol.sum() > least + 1e-6:
            # phase 2 wandered off: the phase-1 point is still the least violation
            u = np.asarray(r1["x"], dtype=float).reshape(-1)[: 4 * n]
            cost, dist, viol = self.evaluate(u, p)
        return ReferenceSolution(u, cost, dist, viol, bool(viol.max() <= 1e-9))


#: Band violation [m] a solve may leave on an instance IPOPT solves with the band satisfied.
FEASIBLE_VIOLATION_TOLERANCE = 1e-5
#: Relative cost gap to IPOPT allowed there.
FEASIBLE_COST_TOLERANCE = 1e-3
#: On an infeasible instance, the violation may exceed the least achievable one by this [m], per stage.
INFEASIBLE_EXCESS_TOLERANCE = 5e-5


@dataclass(frozen=True)
class Verdict:
    """How one solve compares with IPOPT's answer to the same instance."""

    feasible: bool  # IPOPT satisfied the band
    converged: bool
    max_violation: float  # [m]
    violation_excess: float  # max_i (violation_i - reference violation_i) [m]
    last_stage_violation: float  # [m]
    cost_gap: float  # (cost - reference cost) / max(|reference cost|, 1e-9)
    ok: bool


def judge(reference: ReferenceSolution, exit_status: str, cost: float, violation: np.ndarray) -> Verdict:
    """Apply the issue-14 targets: feasible -> Converged, violation <= 1e-5 m, cost within 1e-3 (relative);
    infeasible -> an honest status, within 0.05 mm of the least violation at every stage, back in the band at
    the last stage."""
    converged = exit_status == "Converged"
    excess = float(np.max(violation - reference.violation))
    gap = (cost - reference.cost) / max(abs(reference.cost), 1e-9)
    if reference.feasible:
        ok = converged and float(violation.max()) <= FEASIBLE_VIOLATION_TOLERANCE and gap <= FEASIBLE_COST_TOLERANCE
    else:
        ok = (
            converged and excess <= INFEASIBLE_EXCESS_TOLERANCE and float(violation[-1]) <= FEASIBLE_VIOLATION_TOLERANCE
        )
    return Verdict(reference.feasible, converged, float(violation.max()), excess, float(violation[-1]), gap, ok)


#: The binding workload: this many generated instances, then the first THESIS_START_STEPS steps of the case-2
#: closed loop started as in the thesis (no localisation frames, so the first estimates carry the camera noise).
BINDING_INSTANCES = 300
THESIS_START_STEPS = 300


def binding_workload(seed: int = 0) -> tuple[np.ndarray, dict[str, Any]]:
    """(n, 112) parameter matrix where the band is active, and its description."""
    from atrgen.bench.workload import RecordingController
    from atrgen.formation import FormationConfig
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.runner import simulate
    from atrgen.sim.trajectories import thesis_case

    cfg = FormationConfig()
    insts = generate_instances(cfg, BINDING_INSTANCES, seed=seed)
    rec = RecordingController(IpoptController(cfg))
    simulate(
        thesis_case(2, ts=cfg.Ts, distance=cfg.l),
        rec,
        cfg,
        seed=seed,
        noise=True,
        localisation_steps=0,
        initial_covariance="thesis",  # the thesis's own start: the first estimates carry the camera noise
        max_steps=THESIS_START_STEPS,
    )
    params = np.vstack([np.array([i.p for i in insts]), np.array(rec.params)])
    meta = {
        "source": "atrgen.bench.binding.binding_workload: generated binding instances + the thesis-start closed "
        "loop (case 2, localisation_steps=0, IPOPT controller)",
        "workload": "binding",
        "seed": seed,
        "instances": BINDING_INSTANCES,
        "infeasible_instances_generated": sum(i.kind == "infeasible" for i in insts),
        "thesis_start_steps": THESIS_START_STEPS,
        "steps": int(params.shape[0]),
        "n_parameters": int(params.shape[1]),
    }
    return params, meta
