"""Test doubles shared by the simulation tests (imported by name: pytest puts tests/ on sys.path)."""

from __future__ import annotations


class ReferenceFollower:
    """Feeds the reference input straight through (an exact-model feed-forward): the estimate does not change
    what the robots do, so loop tests see the plant, sensors and filter alone. `calls` counts solves since reset;
    `seen` holds the fleet's keywords of each solve (the obstacles and the previous input, None when not given).
    `horizon` must be the config's N (10 for the built-in one)."""

    name = "feedforward"

    def __init__(self, horizon: int = 10) -> None:
        self.horizon = horizon
        self.calls = 0
        self.seen: list[tuple[object, object]] = []

    def reset(self) -> None:
        self.calls = 0
        self.seen = []

    def solve(self, x_hat, xref, uref, obstacles=None, u_prev=None):
        self.calls += 1
        self.seen.append((obstacles, u_prev))
        return uref[0].copy(), {"exit_status": "Converged", "iterations": 0, "solve_time_ms": 0.0}
