"""Case 3: three ATRs carrying a triangle along the case-2 S-curve while a person steps into their path.

The formation, horizon, sampling time, obstacle margin and input-rate limits are the TOML file `CASE3_TOML`
(shipped with the package; the same file `atrgen build --config` takes). Its solver is built into
`CASE3_CRATE`, apart from the two-robot default crate, so cases 1, 2 and 3 can be run in any order without
rebuilding.

The person stands on the object's reference path (the centroid of the robots' reference positions) where
the object would be `PERSON_ON_PATH_S` seconds into the run: they walk in from `PERSON_SIDE_M` to the right
of the path at 1 m/s, arriving at `PERSON_ARRIVES_S` while the robots are still more than a metre away, stand
`PERSON_STANDS_S` seconds, and walk back out the way they came.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig
from atrgen.problems import read_config
from atrgen.sim.obstacles import PERSON_RADIUS, ObstacleSchedule, WalkingPerson
from atrgen.sim.trajectories import Trajectory, fleet_case

__all__ = [
    "CASE3_TOML",
    "CASE3_CRATE",
    "CASE3_NAME",
    "case3_config",
    "case3_trajectory",
    "case3_obstacles",
    "case3_run_options",
    "PERSON_ON_PATH_S",
    "PERSON_ARRIVES_S",
    "PERSON_STANDS_S",
    "PERSON_SIDE_M",
]

#: The case's solver configuration (robots, formation, N, Ts, obstacles, margin, rate limits).
CASE3_TOML = Path(__file__).with_name("case3.toml")
#: Crate name and directory of the case's solver (relative to the working directory, like `atrgen build`).
CASE3_NAME = "atr_fleet3"
CASE3_CRATE = Path("generated") / CASE3_NAME

#: Where on the object's path the person stands: where the object's reference is at this time [s].
PERSON_ON_PATH_S = 14.0
#: When the person gets there [s], and how long they stand [s].
PERSON_ARRIVES_S = 8.0
PERSON_STANDS_S = 5.0
#: How far to the right of the path the person comes from and goes back to [m].
PERSON_SIDE_M = 2.5


def case3_config() -> FormationConfig:
    """The case's formation config, from `CASE3_TOML`."""
    return FormationConfig.from_dict(read_config(CASE3_TOML))


def case3_trajectory(config: FormationConfig) -> Trajectory:
    """The case-2 S-curve at the config's Ts, carried by its formation."""
    return fleet_case(config.formation_points, config.Ts)


def case3_obstacles(trajectory: Trajectory, ts: float) -> ObstacleSchedule:
    """The person of the case, placed on `trajectory`'s object path (see the module docstring)."""
    k = min(trajectory.n_steps - 1, int(round(PERSON_ON_PATH_S / ts)))
    cx, cy = float(trajectory.X[k].mean()), float(trajectory.Y[k].mean())
    heading = float(trajectory.phi[k, 0])
    # To the right of the direction of travel there.
    side = (cx + PERSON_SIDE_M * math.sin(heading), cy - PERSON_SIDE_M * math.cos(heading))
    person = WalkingPerson(
        start=side,
        stand=(cx, cy),
        leave_to=side,
        arrive_s=PERSON_ARRIVES_S,
        stand_s=PERSON_STANDS_S,
        speed=1.0,
        radius=PERSON_RADIUS,
    )
    return ObstacleSchedule((person,))


def case3_run_options(config: FormationConfig, field: str = "--config") -> dict[str, Any]:
    """The `simulate` keywords case 3 adds for `config`, the same for `atrgen sim` and `atrgen campaign`: the
    person, and the planner's reference that stops short of them (`WaitingPlanner`). ConfigError naming `field`
    when the config's solver does not take exactly the one obstacle."""
    obstacles = case3_obstacles(case3_trajectory(config), config.Ts)
    if config.obstacles != len(obstacles):
        raise ConfigError(f"{field}: obstacles = {config.obstacles}, expected {len(obstacles)} for case 3 (the person)")
    return {"obstacles": obstacles, "reference": "planner"}
