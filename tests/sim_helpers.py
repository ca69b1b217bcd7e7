"""Test doubles shared by the simulation tests (imported by name: pytest puts tests/ on sys.path)."""

from __future__ import annotations


class ReferenceFollower:
    """Feeds the reference input straight through (an exact-model feed-forward): the estimate does not change
    what the robots do, so loop tests see the plant, sensors and filter alone. `calls` counts solves since reset."""

    name = "feedforward"
    horizon = 10

    def __init__(self) -> None:
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def solve(self, x_hat, xref, uref):
        self.calls += 1
        return uref[0].copy(), {"exit_status": "Converged", "iterations": 0, "solve_time_ms": 0.0}
