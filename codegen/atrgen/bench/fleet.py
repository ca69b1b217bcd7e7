"""Fleet instances (issue 13): n robots carrying one object past circular obstacles, with input-rate limits.

An instance is one parameter vector of a fleet `FormationConfig`: a rigid-formation reference (the robots at
their formation positions, moving at 0.1-0.4 m/s on a straight or gently curved path), a start a fraction of a
millimetre off it, a previously applied input `u_prev` that differs from the reference input by more than one
step's allowed change (so the rate limits bind at the first stage), and an obstacle ahead of one robot whose
clearance circle (radius + margin) that robot's reference enters within the horizon, near enough its end that
braking within the rate limits keeps it clear (so the clearance binds). The second obstacle is either ahead of
another robot in the same way or parked far away (the documented way to leave an obstacle slot unused).

`FleetIpopt` is the reference: IPOPT through CasADi on the same cost and rollout with every constraint HARD
(`formation_problem_with_rate_rows(cfg)`'s F1 rows, the rate limits among them, with their box as `g`, the
input box as bounds; atrgen's own crate has the rate limits in U instead, a `RateLimitedBox`). The instances kept by
`feasible_instances` are those on which IPOPT succeeds and on which the obstacle clearance binds at its solution.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from atrgen.bench import stats
from atrgen.bench.binding import TIGHT_IPOPT
from atrgen.constraints import Rectangle
from atrgen.errors import BuildError, ConfigError

__all__ = [
    "TRIANGLE",
    "SQUARE",
    "fleet_config",
    "FleetInstance",
    "generate_instances",
    "FleetIpopt",
    "FleetSolution",
    "FleetVerdict",
    "judge",
    "feasible_instances",
    "closed_loop_workload",
    "run_fleet_bench",
    "open_over_atrgen",
    "format_fleet_table",
    "LOOP_PHASES",
    "loop_phases",
    "format_loop_phase_table",
    "loop_phase_columns",
]

#: Three robots at the corners of an equilateral triangle of side 0.5 m (the issue's example, rounded as there).
TRIANGLE = ((0.0, 0.0), (0.5, 0.0), (0.25, 0.433))
#: Four robots at the corners of a 0.5 m square.
SQUARE = ((0.0, 0.0), (0.5, 0.0), (0.5, 0.5), (0.0, 0.5))
#: Where an unused obstacle is parked [m] (radius 0): every clearance row is then ~1e6 m^2 and inactive.
PARKED = 1.0e3


def fleet_config(robots: int, **overrides: Any) -> Any:
    """The benchmark's and the tests' fleet problem: N = 10, Ts = 0.01 s, the triangle (3) or the square (4),
    two obstacles with a 5 cm margin, |dv| <= 3 m/s^2 Ts and |domega| <= 20 rad/s^2 Ts per step."""
    from atrgen.formation import FormationConfig

    shapes = {3: TRIANGLE, 4: SQUARE}
    if robots not in shapes:
        raise ConfigError(f"robots: got {robots!r}, expected 3 or 4 (the benchmarked fleets)")
    base: dict[str, Any] = dict(robots=robots, formation=shapes[robots], obstacles=2, a_max=3.0, alpha_max=20.0)
    base.update(overrides)
    return FormationConfig(**base)


@dataclass(frozen=True)
class FleetInstance:
    """One parameter vector and how it was made."""

    p: np.ndarray
    speed: float  # reference speed of the object's centre [m/s]
    turn_rate: float  # [rad/s]
    second_obstacle_near: bool


def _rigid_reference(cfg: Any, rng: np.random.Generator, speed: float, turn: float) -> tuple[np.ndarray, np.ndarray]:
    """xref (N+1, 3n), uref (N, 2n): the formation as a rigid body moving at `speed`, turning at `turn`."""
    n, ts, k = cfg.N, cfg.Ts, cfg.robots
    pts = np.array(cfg.formation_points)
    pts = pts - pts.mean(axis=0)  # body frame about the object's centre
    x, y, th = rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)
    xref = np.empty((n + 1, 3 * k))
    uref = np.empty((n, 2 * k))
    for i in range(n + 1):
        c, s = math.cos(th), math.sin(th)
        for j, (bx, by) in enumerate(pts):
            xref[i, 3 * j : 3 * j + 3] = [x + c * bx - s * by, y + s * bx + c * by, th]
        if i < n:
            for j, (_, by) in enumerate(pts):
                # a point of a rigid body turning at `turn`, heading along the body: v = speed - turn * lateral offset
                uref[i, 2 * j : 2 * j + 2] = [speed - turn * by, turn]
            x += speed * ts * math.cos(th + turn * ts / 2)
            y += speed * ts * math.sin(th + turn * ts / 2)
            th += turn * ts
    return xref, uref


def _obstacle_ahead(cfg: Any, rng: np.random.Generator, x0: np.ndarray, speed: float, robot: int) -> list[float]:
    """An obstacle ahead of `robot` whose clearance circle (r + margin) its straight path enters after
    75-95 % of the reference's travel over the horizon: braking within the rate limit keeps it clear, so the
    clearance binds (and the rest of the formation brakes with it)."""
    px, py, th = x0[3 * robot : 3 * robot + 3]
    ahead, side = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
    radius = float(rng.uniform(0.05, 0.3))
    reach = radius + cfg.obstacle_margin
    entry = float(rng.uniform(0.75, 0.95)) * speed * cfg.N * cfg.Ts
    offset = float(rng.uniform(-0.6, 0.6)) * reach
    cx, cy = np.array([px, py]) + ahead * (entry + math.sqrt(reach**2 - offset**2)) + side * offset
    return [float(cx), float(cy), radius]


def generate_instances(config: Any, count: int = 100, seed: int = 0) -> list[FleetInstance]:
    """`count` instances of the fleet problem `config` (needs obstacles >= 1 and rate limits)."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"count: got {count!r}, expected an integer >= 1")
    cfg = config
    if cfg.obstacles < 1 or not cfg.input_rate:
        raise ConfigError(
            f"config: got obstacles = {cfg.obstacles}, rate limits {'on' if cfg.input_rate else 'off'}; expected "
            "at least one obstacle and a_max or alpha_max (the instances make both bind)"
        )
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        speed = float(rng.uniform(0.1, 0.4))
        turn = float(rng.choice([0.0, rng.uniform(-0.5, 0.5)]))
        xref, uref = _rigid_reference(cfg, rng, speed, turn)
        first = int(rng.integers(cfg.robots))
        obstacles = [_obstacle_ahead(cfg, rng, xref[0], speed, first)]
        second_near = False
        for _k in range(1, cfg.obstacles):
            if rng.uniform() < 0.5:
                other = int((first + rng.integers(1, cfg.robots)) % cfg.robots)
                obstacles.append(_obstacle_ahead(cfg, rng, xref[0], speed, other))
                second_near = True
            else:
                obstacles.append([PARKED, PARKED, 0.0])
        x0 = xref[0] + rng.normal(0.0, 0.0002, xref.shape[1]) * np.tile([1.0, 1.0, 5.0], cfg.robots)
        # the last applied input: off the reference by up to ~3 allowed steps, so stage 0's rate rows bind
        step = np.tile([cfg.a_max or 0.0, cfg.alpha_max or 0.0], cfg.robots) * cfg.Ts
        u_prev = uref[0] + rng.uniform(-3.0, 3.0, uref.shape[1]) * step
        p = cfg.pack_parameters(x0, xref, uref, np.array(obstacles), u_prev if cfg.input_rate else None)
        out.append(FleetInstance(p, speed, turn, second_near))
    return out


@dataclass(frozen=True)
class FleetSolution:
    """IPOPT's answer to one instance, or a solver's solution measured the same way."""

    u: np.ndarray
    cost: float
    band_violation_m: float  # max over stages and pairs of |d - d_nominal| - delta, clipped at 0
    clearance_violation_m: float  # max of (r + margin) - ||p - c||, clipped at 0
    rate_violation: float  # max of |du| - bound [m/s or rad/s], clipped at 0
    min_clearance_slack_m: float  # min of ||p - c|| - (r + margin): ~0 where the clearance binds
    max_rate_use: float  # max of |du| / bound: 1 where a rate limit binds
    success: bool  # IPOPT reported success (for a solver's solution: not used)


class FleetIpopt:
    """IPOPT with every constraint of the fleet problem hard, and the metrics every solution is judged by."""

    def __init__(self, config: Any) -> None:
        from atrgen.formation import formation_problem_with_rate_rows

        self.config = cfg = config.with_overrides(distance_constraint="alm")
        prob = formation_problem_with_rate_rows(cfg)
        c_set, u_set = prob.c_set, prob.u_set
        if not isinstance(c_set, Rectangle) or not isinstance(u_set, Rectangle):
            raise ConfigError(f"the fleet problem's sets: got {c_set!r}, {u_set!r}, expected Rectangles")
        self.problem = prob
        self.lbg = np.asarray(c_set.xmin, dtype=float)
        self.ubg = np.asarray(c_set.xmax, dtype=float)
        self.umin = np.asarray(u_set.xmin, dtype=float)
        self.umax = np.asarray(u_set.xmax, dtype=float)
        opts = TIGHT_IPOPT
        nlp = {"x": prob.u, "p": prob.p, "f": prob.cost, "g": prob.f1}
        self._solver = ca.nlpsol("fleet_hard", "ipopt", nlp, opts)
        self._metrics = ca.Function("fleet_metrics", [prob.u, prob.p], [prob.cost, prob.f1])
        n, k = cfg.N, cfg.robots
        self._rows = {
            "band": n * len(cfg.pairs),
            "clearance": n * cfg.obstacles * k,
        }
        self._nominal = np.tile(cfg.pair_distances, n)
        self._rate_bound = self.ubg[self._rows["band"] + self._rows["clearance"] :]

    def evaluate(self, u: np.ndarray, p: np.ndarray, success: bool = True) -> FleetSolution:
        """The cost and every violation of the inputs u, in physical units."""
        cfg = self.config
        cost, f1 = self._metrics(np.asarray(u, dtype=float), p)
        rows = np.asarray(f1, dtype=float).reshape(-1)
        nb, nc = self._rows["band"], self._rows["clearance"]
        d = np.sqrt(np.maximum(rows[:nb], 0.0))
        band = np.max(np.abs(d - self._nominal)) - cfg.delta
        # clearance rows are ||p - c||^2 - R^2 with R = r + margin, R from the parameters
        layout = cfg.layout
        obs = np.asarray(p, dtype=float)[layout.obstacles_offset : layout.u_prev_offset].reshape(-1, 3)
        radius = np.tile(np.repeat(obs[:, 2] + cfg.obstacle_margin, cfg.robots), cfg.N)
        dist = np.sqrt(np.maximum(rows[nb : nb + nc] + radius**2, 0.0))
        slack = dist - radius
        rate = np.abs(rows[nb + nc :])
        return FleetSolution(
            np.asarray(u, dtype=float),
            float(cost),
            float(max(band, 0.0)),
            float(max(-slack.min(), 0.0)),
            float(max((rate - self._rate_bound).max(), 0.0)) if rate.size else 0.0,
            float(slack.min()),
            float((rate / self._rate_bound).max()) if rate.size else 0.0,
            success,
        )

    def initial_guess(self, p: np.ndarray) -> np.ndarray:
        """The reference inputs, clipped to the box (a cold start)."""
        lay = self.config.layout
        uref = np.asarray(p, dtype=float)[lay.uref_offset : lay.obstacles_offset]
        guess: np.ndarray = np.clip(uref, self.umin, self.umax)
        return guess

    def solve(self, p: np.ndarray, u0: np.ndarray | None = None) -> FleetSolution:
        """IPOPT from `u0` (default: the reference inputs)."""
        start = self.initial_guess(p) if u0 is None else np.clip(np.asarray(u0, dtype=float), self.umin, self.umax)
        r = self._solver(x0=start, p=p, lbx=self.umin, ubx=self.umax, lbg=self.lbg, ubg=self.ubg)
        u = np.asarray(r["x"], dtype=float).reshape(-1)
        return self.evaluate(u, p, bool(self._solver.stats()["success"]))


def _held(sol: FleetSolution) -> bool:
    """IPOPT succeeded with every hard constraint held (to 1e-9)."""
    return sol.success and max(sol.band_violation_m, sol.clearance_violation_m, sol.rate_violation) <= 1e-9


def feasible_instances(
    reference: FleetIpopt, instances: list[FleetInstance]
) -> list[tuple[FleetInstance, FleetSolution]]:
    """The instances IPOPT solves with every hard constraint held (1e-9) and the obstacle clearance binding."""
    out = []
    for inst in instances:
        sol = reference.solve(inst.p)
        if _held(sol) and sol.min_clearance_slack_m <= 1e-6:
            out.append((inst, sol))
    return out


#: A solve is within the targets when the band and the rate limits hold to this [m, m/s, rad/s] ...
VIOLATION_TOLERANCE = 1e-5
#: ... the clearance to this [m]: the solver stops at a residual of delta_tolerance = 5e-6 on the row
#: ||p - c||^2 - R^2, i.e. 5e-6 / (2 R) m, up to 2.5e-5 m for the smallest R = r + margin = 0.1 m here ...
CLEARANCE_TOLERANCE = 3e-5
#: ... and its cost is within this relative gap of IPOPT's (or lower), relative to |IPOPT's cost| or, below it,
#: stats.COST_FLOOR (1e-6, as in every other benchmark: the closed loop's driving steps track the reference with
#: IPOPT's cost 1e-26-3e-13, and with a floor of 1e-9 an excess of 3e-11 counted as a 3 % gap).
COST_TOLERANCE = 1e-3


@dataclass(frozen=True)
class FleetVerdict:
    """How one solve compares with IPOPT's answer to the same instance."""

    converged: bool
    max_violation: float  # the largest of the band, clearance and rate violations
    cost_gap: float  # (cost - reference cost) / max(|reference cost|, stats.COST_FLOOR)
    constraints_within: bool  # every violation within its tolerance
    ok: bool


def judge(reference: FleetSolution, exit_status: str, solution: FleetSolution) -> FleetVerdict:
    """Converged, band and rates within VIOLATION_TOLERANCE, clearance within CLEARANCE_TOLERANCE, cost within
    COST_TOLERANCE of IPOPT's (or lower)."""
    converged = exit_status == "Converged"
    violation = max(solution.band_violation_m, solution.clearance_violation_m, solution.rate_violation)
    within = max(solution.band_violation_m, solution.rate_violation) <= VIOLATION_TOLERANCE
    within = within and solution.clearance_violation_m <= CLEARANCE_TOLERANCE
    gap = float(stats.relative_cost_gap(np.asarray(solution.cost), np.asarray(reference.cost)))
    ok = converged and within and gap <= COST_TOLERANCE
    return FleetVerdict(converged, violation, gap, within, ok)


# -- a closed-loop workload: the formation stops short of a person, then goes on ------------------------------

#: The closed loop's reference speed [m/s], how far ahead of robot 1 the person's clearance circle begins [m] and
#: their radius [m], the steps during which they stand there (parked away before and after), and how far robot
#: 1's reference runs into the clearance circle before it waits for the person to go [m].
LOOP_SPEED, LOOP_DISTANCE, LOOP_RADIUS = 0.3, 0.15, 0.1
LOOP_STEPS, LOOP_PERSON, LOOP_OVERRUN = 300, (20, 200), 0.01


def closed_loop_workload(config: Any) -> tuple[np.ndarray, list[FleetSolution]]:
    """The parameters of every step of a short closed loop, and IPOPT's solution of each.

    The formation's reference drives along +X at LOOP_SPEED; from step LOOP_PERSON[0] to LOOP_PERSON[1] a person
    (radius LOOP_RADIUS) stands ahead of robot 1, and the reference, as a planner that sees them would, stops
    with robot 1's point LOOP_OVERRUN inside the clearance circle and waits until they are gone. So the robots
    brake within the rate limits, wait at the circle with the clearance binding, and accelerate again within the
    limits. (A reference that runs on while the robots are blocked pulls them into the circle ever harder: there
    the solver mostly stops at the iteration limit, docs/BENCHMARKS.md.) The plant is the controller's own
    model (RK4), the controller IPOPT (hard constraints, warm-started), u_prev the input it applied last.
    """
    from atrgen.formation import rk4_step, unicycle_rhs

    cfg = config
    reference = FleetIpopt(cfg)
    k, n, ts = cfg.robots, cfg.N, cfg.Ts
    pts = np.array(cfg.formation_points)
    pts = pts - pts.mean(axis=0)
    total = LOOP_STEPS + n + 1
    # the reference's speed per step: on, off from where robot 1's point is LOOP_OVERRUN inside the circle until
    # the person has gone, on again
    pause = int(round((LOOP_DISTANCE + LOOP_OVERRUN) / (LOOP_SPEED * ts)))
    speed = np.full(total, LOOP_SPEED)
    speed[pause : LOOP_PERSON[1]] = 0.0
    travelled = np.concatenate([[0.0], np.cumsum(speed[:-1] * ts)])
    xref = np.zeros((total, 3 * k))
    for j, (bx, by) in enumerate(pts):
        xref[:, 3 * j] = bx + travelled
        xref[:, 3 * j + 1] = by
    uref = np.zeros((total, 2 * k))
    uref[:, 0::2] = speed[:, None]
    person = [pts[0, 0] + LOOP_DISTANCE + LOOP_RADIUS + cfg.obstacle_margin, pts[0, 1], LOOP_RADIUS]
    parked = [PARKED, PARKED, 0.0]
    x, u_prev = xref[0].copy(), uref[0].copy()
    guess = None
    params, solutions = [], []
    for step in range(LOOP_STEPS):
        near = LOOP_PERSON[0] <= step < LOOP_PERSON[1]
        obstacles = np.array([person if near else parked] + [parked] * (cfg.obstacles - 1))
        p = cfg.pack_parameters(x, xref[step : step + n + 1], uref[step : step + n], obstacles, u_prev)
        sol = reference.solve(p, guess)
        params.append(p)
        solutions.append(sol)
        u0 = sol.u[: cfg.nu]
        x = rk4_step(unicycle_rhs, x, u0, ts)
        u_prev = u0.copy()
        guess = np.concatenate([sol.u[cfg.nu :], sol.u[-cfg.nu :]])
    return np.array(params), solutions


#: The closed loop's phases (name, first step, step after the last), as docs/BENCHMARKS.md splits the loop: the
#: person stands ahead from step LOOP_PERSON[0], the robots brake, wait at the circle until LOOP_PERSON[1] and
#: accelerate again.
LOOP_PHASES = (
    ("driving, the person not yet near", 0, 40),
    ("braking", 40, 60),
    ("waiting at the circle", 60, LOOP_PERSON[1]),
    ("accelerating again", LOOP_PERSON[1], 240),
    ("driving on", 240, LOOP_STEPS),
)


def loop_phases(res: Any) -> list[dict[str, Any]]:
    """Per phase of a replay of the closed loop (LOOP_PHASES): the median wall time [µs], the median inner
    iterations and how many solves converged."""
    if len(res.wall_s) != LOOP_STEPS:
        raise ConfigError(f"results: got {len(res.wall_s)} solves, expected the closed loop's {LOOP_STEPS}")
    out = []
    for name, first, end in LOOP_PHASES:
        out.append(
            {
                "phase": name,
                "steps": [first, end - 1],
                "median_us": float(np.median(res.wall_s[first:end]) * 1e6),
                "inner_median": float(np.median(res.inner_iterations[first:end])),
                "converged": sum(status == "Converged" for status in res.exit_status[first:end]),
                "solves": end - first,
            }
        )
    return out


def _duration(us: float) -> str:
    """A time to three significant digits in the unit that suits it."""
    for unit, scale in (("s", 1e6), ("ms", 1e3)):
        if us >= scale:
            return f"{us / scale:.3g} {unit}"
    return f"{us:.3g} µs"


def format_loop_phase_table(columns: dict[str, list[dict[str, Any]]]) -> str:
    """Markdown: the closed loop by phase, one column per replay (its `loop_phases`), each cell the median time,
    the median inner iterations and the converged solves of that phase."""
    names = list(columns)
    head = "| phase (steps) | " + " | ".join(names) + " |\n" + "|---|" + "---|" * len(names) + "\n"
    rows = []
    for k, (name, first, end) in enumerate(LOOP_PHASES):
        cells = []
        for column in names:
            ph = columns[column][k]
            cells.append(f"{_duration(ph['median_us'])}, {ph['inner_median']:.0f}, {ph['converged']}/{ph['solves']}")
        rows.append(f"| {name} ({first}–{end - 1}) | " + " | ".join(cells) + " |")
    return head + "\n".join(rows) + "\n"


def loop_phase_columns(summaries: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The closed-loop replays of `run_fleet_bench`'s summaries by phase, keyed 'atrgen n=3' etc."""
    return {
        name.split(" closed loop")[0]: r["loop_phases"]
        for s in summaries
        for name, r in s["runs"].items()
        if "loop_phases" in r
    }


# -- the benchmark: atrgen against Optimization Engine on the same instances ---------------------------------

#: OpEn's templates print the bounds as Python writes floats, so C's +inf becomes this (every clearance row of
#: an instance is below 4e6 m^2, the parked obstacles' included).
OPEN_INFINITY = 1e12


def _open_problem(reference: FleetIpopt) -> tuple[Any, str]:
    """The fleet problem for opengen in its ALM form: the same cost, the band and clearance rows, and the input
    box; and a digest of it. OpEn has no set for the input-rate limits, so they stay ALM rows of its F1 (atrgen's
    crate has them in U, projected on exactly).

    The multipliers' set Y is OpEn's default (a box of 1e12): OpEn has no exact-penalty mode, and atrgen's
    BallInf(band_penalty_weight) there only clips the multipliers, after which OpEn's stopping rule reports
    convergence at infeasible points (measured: 0 of 15 within the targets with it)."""
    import hashlib

    import opengen as og

    prob = reference.problem
    upper = np.minimum(reference.ubg, OPEN_INFINITY)
    og_problem = (
        og.builder.Problem(prob.u, prob.p, prob.cost)
        .with_aug_lagrangian_constraints(
            prob.f1,
            og.constraints.Rectangle(reference.lbg.tolist(), upper.tolist()),
        )
        .with_constraints(og.constraints.Rectangle(reference.umin.tolist(), reference.umax.tolist()))
    )
    digest = hashlib.sha256((str(prob.cost) + str(prob.f1)).encode() + reference.lbg.tobytes() + upper.tobytes())
    return og_problem, digest.hexdigest()


def _build_atrgen(cfg: Any, out: Path, log: Callable[[str], None]) -> Path:
    """The atrgen crate of `cfg` in `out`, built in the benchmark's target dir; its in-process bench binary."""
    from atrgen.bench.cargo_env import cargo_target_dir
    from atrgen.bench.harness import bench_target_dir
    from atrgen.build import build_spec
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    spec = formation_spec(cfg)
    name = out.name
    log(f"building the atrgen crate {name} (release) ...")
    with cargo_target_dir(bench_target_dir()):
        build_spec(
            spec,
            BuildSettings(name=name, out_dir=out),
            echo=lambda line: None,
        )
    binary = bench_target_dir() / "release" / f"{name}-bench"
    if not binary.is_file():
        raise BuildError(f"the atrgen build of {name} left no {binary}")
    return binary


def _judged(
    res: Any, params: np.ndarray, refs: list[FleetSolution], reference: FleetIpopt
) -> tuple[dict[str, Any], np.ndarray]:
    """The figures of one replay: times and iterations of every solve, the verdicts against IPOPT on the problems
    IPOPT solves with every constraint held (the others have no hard-constrained reference); and, per solve,
    whether it is within the targets (False where it is not judged)."""
    judged = [k for k, sol in enumerate(refs) if _held(sol)]
    verdicts = [judge(refs[k], res.exit_status[k], reference.evaluate(res.solutions[k], params[k])) for k in judged]
    within = np.zeros(len(refs), dtype=bool)
    within[judged] = [v.ok for v in verdicts]
    figures = {
        "wall": stats.time_summary(res.wall_s),
        "inner_iterations": stats.iteration_summary(res.inner_iterations),
        "outer_iterations": stats.iteration_summary(res.outer_iterations),
        "converged": sum(v.converged for v in verdicts),
        "within_targets": sum(v.ok for v in verdicts),
        "max_violation": max(v.max_violation for v in verdicts),
        "max_cost_gap": max(v.cost_gap for v in verdicts),
        "solves": len(verdicts),
    }
    return figures, within


def open_over_atrgen(
    atrgen_s: np.ndarray, open_s: np.ndarray, atrgen_ok: np.ndarray, open_ok: np.ndarray
) -> dict[str, Any]:
    """OpEn / atrgen, ratio of the median solve times over the whole workload and, at equal accuracy, over only
    the solves both got within the targets (`stats.ratio_where_both_ok`; None with 0 solves when there are none)."""
    both, solves = stats.ratio_where_both_ok(open_s, atrgen_s, open_ok, atrgen_ok)
    every = stats.ratio(float(np.median(open_s)), float(np.median(atrgen_s)))
    return {"all": every, "both_within_targets": both, "both_within_targets_solves": solves}


def run_fleet_bench(
    robots: int,
    out: Path,
    count: int = 60,
    seed: int = 0,
    repeats: int = 5,
    log: Callable[[str], None] = print,
    loop: bool = True,
) -> dict[str, Any]:
    """atrgen and OpEn, in-process, on two workloads of the fleet problem: the closed loop of
    `closed_loop_workload` (warm: each solve from the previous one's solution, as in a controller) and the random
    instances IPOPT keeps (cold: u = 0, y = 0, the initial penalty). `loop=False` leaves the closed loop out.

    Both solvers get the same problem (ALM form), the same settings (the built-in problem's) and the same
    workload; each program replays it `repeats` times, interleaved, and each solve's time is its median over
    the passes (`harness.replay_interleaved`). Every solution is judged against IPOPT's by `judge`; the
    speed ratio OpEn / atrgen is taken over all solves and over those both got within the targets
    (`open_over_atrgen`).
    """
    from atrgen.bench import opengen_peer
    from atrgen.bench.formulation import BenchProblem
    from atrgen.bench.harness import Run, replay_interleaved
    from atrgen.bench.records import write_workload

    cfg = fleet_config(robots)
    out = Path(out).resolve()
    work = out / f"fleet{robots}"
    work.mkdir(parents=True, exist_ok=True)
    reference = FleetIpopt(cfg)
    loop_params, loop_refs = np.zeros((0, cfg.n_parameters)), list[FleetSolution]()
    if loop:
        log(f"n = {robots}: the closed loop ({LOOP_STEPS} steps, IPOPT controller) ...")
        loop_params, loop_refs = closed_loop_workload(cfg)
    log(f"n = {robots}: {count} random instances, IPOPT references (hard constraints) ...")
    kept = feasible_instances(reference, generate_instances(cfg, count, seed=seed))
    if not kept:
        raise ConfigError(f"count: got {count}, of which IPOPT kept none; expected a larger count")
    inst_params = np.array([inst.p for inst, _ in kept])
    loop_file, inst_file = work / "loop.f64", work / "instances.f64"
    if loop:
        write_workload(loop_file, loop_params)
    write_workload(inst_file, inst_params)

    atrgen_bin = _build_atrgen(cfg, work / f"atr_fleet{robots}", log)
    log("building Optimization Engine's solver for the same problem ...")
    og_problem, digest = _open_problem(reference)
    prob = reference.problem
    stand_in = BenchProblem(
        prob.u,
        prob.p,
        prob.cost,
        prob.f1,
        ca.SX(0, 1),
        reference.umin,
        reference.umax,
        0.0,
        cfg.delta,
        cfg.N,
        "atrgen.bench.fleet",
    )
    open_build = opengen_peer.build(
        stand_in, cfg.solver.to_dict(), work / "open", f"open_fleet{robots}", log, og_problem, digest
    )
    summary: dict[str, Any] = {
        "robots": robots,
        "loop_steps": len(loop_refs),
        "loop_steps_ipopt_feasible": sum(_held(s) for s in loop_refs),
        "instances_generated": count,
        "instances_kept": len(kept),
        "seed": seed,
        "repeats": repeats,
        "config": {k: v for k, v in cfg.to_dict().items() if k != "solver"},
        "solver_settings": cfg.solver.to_dict(),
        "runs": {},
        "open_over_atrgen_median": {},
    }
    workloads = [("random instances, cold", "cold", inst_file, inst_params, [sol for _, sol in kept])]
    if loop:
        workloads.insert(0, ("closed loop, warm", "warm", loop_file, loop_params, loop_refs))
    for label, mode, workload, params, refs in workloads:
        runs = [
            Run(f"atrgen n={robots} {label}", "atrgen", "in-process", mode, None, ""),
            Run(f"OpEn n={robots} {label}", "OpEn", "in-process", mode, None, ""),
        ]
        log(f"replaying {label}: {len(refs)} problems, {repeats} interleaved passes ...")
        replay_interleaved(
            [(runs[0], atrgen_bin, mode, ()), (runs[1], open_build["bench_binary"], mode, ())], workload, work, repeats
        )
        walls, within = [], []
        for run in runs:
            if run.results is None:
                raise BuildError(f"{run.name}: the replay left no results")
            summary["runs"][run.name], ok = _judged(run.results, params, refs, reference)
            if mode == "warm":
                summary["runs"][run.name]["loop_phases"] = loop_phases(run.results)
            walls.append(run.results.wall_s)
            within.append(ok)
        summary["open_over_atrgen_median"][label] = open_over_atrgen(walls[0], walls[1], within[0], within[1])
    return summary


def format_fleet_table(summaries: list[dict[str, Any]]) -> str:
    """The Markdown rows of docs/BENCHMARKS.md's fleet table."""
    head = (
        "| run | solves | median µs | p90 µs | max µs | inner it. median / max | converged | within targets (judged) "
        "| max violation | max cost gap | OpEn / atrgen, median (all; both within targets) |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    for s in summaries:
        for name, r in s["runs"].items():
            label = name.split(" ", 2)[2]
            ratio = "—"
            if name.startswith("OpEn"):
                o = s["open_over_atrgen_median"][label]
                both = o["both_within_targets"]
                both_txt = "none both within" if both is None else f"{both:.2f} on {o['both_within_targets_solves']}"
                ratio = f"{o['all']:.2f}; {both_txt}"
            rows.append(
                f"| {name} | {r['wall']['n']} | {r['wall']['median_us']:.1f} | {r['wall']['p90_us']:.1f} | "
                f"{r['wall']['max_us']:.1f} | {r['inner_iterations']['median']:.0f} / "
                f"{r['inner_iterations']['max']:.0f} | {r['converged']}/{r['solves']} | "
                f"{r['within_targets']}/{r['solves']} | {r['max_violation']:.1e} | {r['max_cost_gap']:+.1e} | {ratio} |"
            )
    return head + "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> None:
    """`python -m atrgen.bench.fleet [--robots 3 --robots 4] [--count 60] [--repeats 5] [--no-loop] --out DIR`: the rows
    of docs/BENCHMARKS.md (and the closed loop by phase), printed and written to DIR/fleet.md and DIR/fleet.json."""
    import json

    import click

    @click.command()
    @click.option("--robots", "robots", type=click.IntRange(3, 4), multiple=True, default=(3, 4), show_default=True)
    @click.option("--count", type=click.IntRange(1, 10_000), default=60, show_default=True)
    @click.option("--seed", type=int, default=0, show_default=True)
    @click.option("--repeats", type=click.IntRange(1, 50), default=5, show_default=True)
    @click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("out/bench-fleet"))
    @click.option("--loop/--no-loop", default=True, show_default=True, help="Replay the closed loop too.")
    def command(robots: tuple[int, ...], count: int, seed: int, repeats: int, out: Path, loop: bool) -> None:
        def log(line: str) -> None:
            click.echo(line, err=True)

        summaries = [run_fleet_bench(n, out, count, seed, repeats, log, loop) for n in robots]
        table = format_fleet_table(summaries)
        phases = loop_phase_columns(summaries)
        if phases:
            table += "\nThe closed loop by phase (median wall time, median inner iterations, converged):\n\n"
            table += format_loop_phase_table(phases)
        out.mkdir(parents=True, exist_ok=True)
        (out / "fleet.md").write_text(table, encoding="utf-8")
        (out / "fleet.json").write_text(json.dumps(summaries, indent=1, default=str), encoding="utf-8")
        click.echo(table)

    command.main(args=argv, prog_name="python -m atrgen.bench.fleet", standalone_mode=True)


if __name__ == "__main__":
    main()
