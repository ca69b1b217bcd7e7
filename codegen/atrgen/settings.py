"""Typed, validated configuration: what the solver does (`SolverSettings`) and how it is built (`BuildSettings`).

A value the Rust runtime would reject (`Settings::validate`) is rejected here, at build time,
with the allowed range in the message.
"""

from __future__ import annotations

import keyword
import math
import re
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from atrgen.constraints import rust_f64
from atrgen.errors import ConfigError

__all__ = ["SolverSettings", "BuildSettings", "RUST_KEYWORDS", "check_unknown_keys"]


def check_unknown_keys(cls: type, data: dict[str, Any], where: str) -> None:
    """Reject keys of `data` that are not fields of the dataclass `cls`, naming them."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))}, expected one of {sorted(known)}")


def _float_in(name: str, value: object, lo: float, hi: float, *, lo_open: bool, hi_open: bool) -> float:
    """Check lo <(=) value <(=) hi; the message spells out the interval."""
    interval = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"SolverSettings.{name}: got {value!r}, expected a number in {interval}")
    f = float(value)
    ok = math.isfinite(f) or (hi == math.inf and f == math.inf and not hi_open)
    ok = ok and (f > lo if lo_open else f >= lo) and (f < hi if hi_open else f <= hi)
    if not ok:
        raise ConfigError(f"SolverSettings.{name}: got {value!r}, expected a number in {interval}")
    return f


def _int_in(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(f"SolverSettings.{name}: got {value!r}, expected an integer in [{lo}, {hi}]")
    return value


@dataclass(frozen=True)
class SolverSettings:
    """The runtime's `atrgen_runtime::Settings`, field for field (max_duration in seconds).

    Defaults follow Optimization Engine's (REFERENCE §6).
    """

    tolerance: float = 1e-4
    delta_tolerance: float = 1e-4
    initial_tolerance: float = 1e-4
    tolerance_update_factor: float = 0.1
    initial_penalty: float = 1.0
    penalty_update_factor: float = 1.75
    sufficient_decrease_coefficient: float = 0.1
    max_outer_iterations: int = 10
    max_inner_iterations: int = 500
    max_duration: float = 5.0
    lbfgs_memory: int = 10
    # Y is the weight of an exact penalty on F1 ∈ C (a soft constraint); see the runtime's Settings.
    exact_penalty: bool = False
    # PANOC's direction: L-BFGS (false) or the Gauss–Newton model solved over the stages (true), which needs a
    # problem lowered from an OptimalControlProblem with a box U (the crate then has NAME_stage_model).
    gauss_newton: bool = False

    def __post_init__(self) -> None:
        inf = math.inf
        _float_in("tolerance", self.tolerance, 0.0, inf, lo_open=True, hi_open=True)
        _float_in("delta_tolerance", self.delta_tolerance, 0.0, inf, lo_open=True, hi_open=True)
        _float_in("initial_tolerance", self.initial_tolerance, 0.0, inf, lo_open=True, hi_open=True)
        if float(self.initial_tolerance) < float(self.tolerance):
            raise ConfigError(
                f"SolverSettings.initial_tolerance: got {self.initial_tolerance!r}, "
                f"expected a number >= tolerance = {self.tolerance!r}"
            )
        _float_in("tolerance_update_factor", self.tolerance_update_factor, 0.0, 1.0, lo_open=True, hi_open=False)
        _float_in("initial_penalty", self.initial_penalty, 0.0, inf, lo_open=True, hi_open=True)
        _float_in("penalty_update_factor", self.penalty_update_factor, 1.0, inf, lo_open=True, hi_open=True)
        _float_in(
            "sufficient_decrease_coefficient",
            self.sufficient_decrease_coefficient,
            0.0,
            1.0,
            lo_open=True,
            hi_open=True,
        )
        _int_in("max_outer_iterations", self.max_outer_iterations, 1, 1_000_000)
        _int_in("max_inner_iterations", self.max_inner_iterations, 1, 100_000_000)
        # Rust holds it as a Duration (whole nanoseconds); a shorter one rounds to zero, which it rejects.
        _float_in("max_duration", self.max_duration, 1e-9, 1e9, lo_open=False, hi_open=False)
        _int_in("lbfgs_memory", self.lbfgs_memory, 1, 1000)
        if not isinstance(self.exact_penalty, bool):
            raise ConfigError(f"SolverSettings.exact_penalty: got {self.exact_penalty!r}, expected true or false")
        if not isinstance(self.gauss_newton, bool):
            raise ConfigError(f"SolverSettings.gauss_newton: got {self.gauss_newton!r}, expected true or false")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type == "float" and isinstance(v, int):
                object.__setattr__(self, f.name, float(v))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SolverSettings:
        """Build from a mapping (e.g. a TOML table), rejecting unknown keys by name."""
        if not isinstance(data, dict):
            raise ConfigError(f"solver: got {data!r}, expected a table of settings")
        check_unknown_keys(cls, data, "solver")
        return cls(**data)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for the manifest)."""
        return asdict(self)

    def rust_fields(self) -> list[tuple[str, str]]:
        """(field, Rust expression) pairs for a `Settings { .. }` literal."""
        out = []
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "max_duration":
                out.append((f.name, f"std::time::Duration::from_secs_f64({rust_f64(v)})"))
            elif f.type == "bool":
                out.append((f.name, "true" if v else "false"))
            elif f.type == "int":
                out.append((f.name, f"{v}_usize"))
            else:
                out.append((f.name, rust_f64(v)))
        return out


RUST_KEYWORDS = frozenset(
    "as async await break const continue crate dyn else enum extern false fn for if impl in let loop match mod "
    "move mut pub ref return self Self static struct super trait true type unsafe use where while abstract become "
    "box do final gen macro override priv try typeof unsized virtual yield union".split()
)
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_TRIPLE_RE = re.compile(r"^[a-z0-9_]+(-[a-z0-9_.]+){1,4}$")


@dataclass(frozen=True)
class BuildSettings:
    """Where and how the crate is generated and built.

    `name` becomes the crate name, the C symbol prefix and the binary name `NAME-server`.
    """

    name: str = "atr_formation"
    out_dir: Path = Path("generated/atr_formation")
    debug: bool = False
    target: str | None = None
    vendor: bool = False
    static: bool = False  # link the C library in (+crt-static): the binary runs on any Linux of its architecture

    def __post_init__(self) -> None:
        name = self.name
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ConfigError(
                f"BuildSettings.name: got {name!r}, expected a lowercase snake_case Rust identifier ([a-z][a-z0-9_]*)"
            )
        if name in RUST_KEYWORDS or keyword.iskeyword(name):
            raise ConfigError(f"BuildSettings.name: got {name!r}, expected a name that is not a Rust/Python keyword")
        if len(name) > 64:
            raise ConfigError(f"BuildSettings.name: got {len(name)} characters, expected at most 64")
        # the crate's own dependencies (and std's crates): a crate named like one has two of them in scope
        if name in {
            "atrgen_runtime",
            "runtime",
            "server",
            "std",
            "core",
            "alloc",
            "proc_macro",
            "test",
            "serde",
            "serde_json",
            "serde_derive",
            "serde_core",
            "cc",
            "libc",
        }:
            raise ConfigError(f"BuildSettings.name: got {name!r}, expected a name that does not clash with a crate")
        if not isinstance(self.out_dir, (str, Path)):
            raise ConfigError(f"BuildSettings.out_dir: got {self.out_dir!r}, expected a path")
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if not isinstance(self.debug, bool):
            raise ConfigError(f"BuildSettings.debug: got {self.debug!r}, expected true or false")
        if not isinstance(self.vendor, bool):
            raise ConfigError(f"BuildSettings.vendor: got {self.vendor!r}, expected true or false")
        if not isinstance(self.static, bool):
            raise ConfigError(f"BuildSettings.static: got {self.static!r}, expected true or false")
        if self.target is not None and (not isinstance(self.target, str) or not _TRIPLE_RE.match(self.target)):
            raise ConfigError(
                f"BuildSettings.target: got {self.target!r}, expected a target triple like x86_64-unknown-linux-gnu"
            )

    @property
    def profile(self) -> str:
        """Cargo profile directory name."""
        return "debug" if self.debug else "release"

    @property
    def server_binary_name(self) -> str:
        """File name of the server executable."""
        return f"{self.name}-server"
