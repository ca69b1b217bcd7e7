"""The problems `atrgen build` can build: built-in ones by name, and Python files defining `problem()`.

A problem source turns the table of an optional `--config` TOML file into a `ProblemSpec`, everything
`build_crate` needs besides the build settings. The generic commands only ever see sources, so the
two-ATR formation problem is one registered entry (`atr_formation`), not a special case of `build`.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from atrgen.errors import AtrgenError, ConfigError

if TYPE_CHECKING:
    from atrgen.formation import FormationConfig
    from atrgen.ocp import OptimalControlProblem
    from atrgen.problem import Problem
    from atrgen.settings import SolverSettings

__all__ = [
    "DEFAULT_PROBLEM",
    "BuiltinProblem",
    "ProblemFile",
    "ProblemSource",
    "ProblemSpec",
    "builtin_problems",
    "describe_user_error",
    "formation_spec",
    "problem_source",
    "read_config",
    "register",
]

#: What `atrgen build` builds without a PROBLEM argument.
DEFAULT_PROBLEM = "atr_formation"


@dataclass(frozen=True)
class ProblemSpec:
    """A problem ready for `build_crate`: the problem itself and what goes into the crate around it."""

    default_name: str
    problem: Problem | OptimalControlProblem
    solver: SolverSettings | None
    description: str
    extra_manifest: dict[str, Any] = field(default_factory=dict)
    notes: str = ""


class ProblemSource(Protocol):
    """Something `atrgen build` can turn into a crate."""

    def load(self, config: Mapping[str, Any] | None) -> ProblemSpec:
        """The problem for the `--config` table (None: no --config)."""
        ...


@dataclass(frozen=True)
class BuiltinProblem:
    """A problem shipped with atrgen, built by name; `config_keys` documents what its --config may hold."""

    name: str
    summary: str
    config_keys: str
    make: Callable[[Mapping[str, Any] | None], ProblemSpec]

    def load(self, config: Mapping[str, Any] | None) -> ProblemSpec:
        """The problem for the `--config` table."""
        return self.make(config)


_BUILTIN: dict[str, BuiltinProblem] = {}


def register(problem: BuiltinProblem) -> BuiltinProblem:
    """Make `problem` buildable as `atrgen build NAME`."""
    if problem.name in _BUILTIN:
        raise ConfigError(f"built-in problem {problem.name!r} is registered twice")
    _BUILTIN[problem.name] = problem
    return problem


def builtin_problems() -> dict[str, BuiltinProblem]:
    """The registered built-in problems by name."""
    return dict(_BUILTIN)


def read_config(path: Path) -> dict[str, Any]:
    """The table of a `--config` TOML file (ConfigError naming the file otherwise)."""
    import toml

    try:
        data = toml.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"--config: got {str(path)!r}, expected an existing TOML file") from None
    except (toml.TomlDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"--config: {str(path)!r} is not valid TOML ({err})") from None
    return dict(data)


# -- the two-ATR formation problem ----------------------------------------------------------------------


def formation_spec(config: FormationConfig) -> ProblemSpec:
    """The formation problem of `config` (two ATRs by default), as `atrgen build` and `atrgen sim` build it."""
    from atrgen.formation import formation_notes, formation_problem

    return ProblemSpec(
        default_name=DEFAULT_PROBLEM,
        problem=formation_problem(config),
        solver=config.solver,
        description="Two-ATR constant-distance NMPC (thesis approach C)"
        if config.is_two_robot_default
        else f"{config.robots}-ATR formation NMPC ({config.obstacles} obstacles"
        f"{', input-rate limits' if config.input_rate else ''})",
        extra_manifest={"formation": {k: v for k, v in config.to_dict().items() if k != "solver"}},
        notes=formation_notes(config),
    )


def _formation_from_config(config: Mapping[str, Any] | None) -> ProblemSpec:
    from atrgen.formation import FormationConfig

    return formation_spec(FormationConfig.from_dict(config) if config is not None else FormationConfig())


register(
    BuiltinProblem(
        name=DEFAULT_PROBLEM,
        summary="two differential-drive ATRs carrying one object at 0.5 m ± 5 mm (thesis approach C)",
        config_keys="N, Ts, q, qf, r, l, delta, v_max, w_max, discretisation, Q, Qf, R, distance_constraint, "
        "band_penalty_weight, robots, formation, obstacles, obstacle_margin, a_max, alpha_max and a [solver] table",
        make=_formation_from_config,
    )
)


# -- a user's Python file -------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProblemFile:
    """A Python file whose `problem()` returns a Problem or OptimalControlProblem (`solver_settings()` optional)."""

    path: Path

    @property
    def default_name(self) -> str:
        """The crate name made from the file name (lowercase snake_case)."""
        name = re.sub(r"[^a-z0-9_]", "_", self.path.stem.lower())
        return name if re.match(r"^[a-z]", name) else f"p_{name}"

    def load(self, config: Mapping[str, Any] | None) -> ProblemSpec:
        """Import the file and call its functions; --config may hold only a [solver] table."""
        from atrgen.settings import SolverSettings

        problem, solver = self._call_user_functions()
        if config is not None:
            unknown = sorted(set(config) - {"solver"})
            if unknown:
                raise ConfigError(f"--config: unknown key(s) {unknown} for a PROBLEM file, expected only [solver]")
            solver = SolverSettings.from_dict(config.get("solver", {}))
        if solver is not None and not isinstance(solver, SolverSettings):
            raise ConfigError(f"solver_settings(): got {type(solver).__name__}, expected SolverSettings")
        return ProblemSpec(self.default_name, problem, solver, f"atrgen solver for {self.path.name}")

    def _call_user_functions(self) -> tuple[Any, Any]:
        path = self.path
        spec = importlib.util.spec_from_file_location(f"atrgen_user_problem_{abs(hash(str(path)))}", path)
        if spec is None or spec.loader is None:
            raise ConfigError(f"PROBLEM: got {str(path)!r}, expected a Python file")
        module = importlib.util.module_from_spec(spec)
        sys.path.insert(0, str(path.parent.resolve()))
        try:
            spec.loader.exec_module(module)
        except AtrgenError:
            raise
        except Exception as err:  # the user's file may raise anything; report it as a config error
            raise ConfigError(f"PROBLEM: importing {str(path)!r} failed: {self._where(err)}") from None
        finally:
            sys.path.pop(0)
        fn = getattr(module, "problem", None)
        if not callable(fn):
            raise ConfigError(f"PROBLEM: {str(path)!r} has no function problem(), expected one returning a Problem")
        try:
            prob = fn()
        except AtrgenError:
            raise
        except Exception as err:  # same: user code
            raise ConfigError(f"PROBLEM: problem() in {str(path)!r} failed: {self._where(err)}") from None
        settings_fn = getattr(module, "solver_settings", None)
        if not callable(settings_fn):
            return prob, None
        try:
            return prob, settings_fn()
        except AtrgenError:
            raise
        except Exception as err:  # user code, as above
            raise ConfigError(f"PROBLEM: solver_settings() in {str(path)!r} failed: {self._where(err)}") from None

    def _where(self, err: BaseException) -> str:
        return describe_user_error(err, self.path)


#: atrgen's own source directory: frames in it are not the user's.
_PACKAGE_DIR = Path(__file__).resolve().parent


def describe_user_error(err: BaseException, user_file: Path | None = None) -> str:
    """`ValueError: ... (at rosen.py:12, in problem: <the line>)`: an exception from user code, with its place.

    The place is the last frame of the traceback in `user_file`, or (without one) the last frame outside
    atrgen and installed packages, i.e. the user's own line that raised.
    """
    text = f"{type(err).__name__}: {err}"
    if isinstance(err, SyntaxError) and err.lineno is not None and err.filename:
        return f"{text} (at {Path(err.filename).name}:{err.lineno})"

    def is_users(filename: str) -> bool:
        path = Path(filename).resolve()
        if user_file is not None:
            return path == user_file.resolve()
        return _PACKAGE_DIR not in path.parents and "site-packages" not in path.parts and path.is_file()

    mine = [frame for frame in traceback.extract_tb(err.__traceback__) if is_users(frame.filename)]
    if not mine:
        return text
    frame = mine[-1]
    return f"{text} (at {Path(frame.filename).name}:{frame.lineno}, in {frame.name}: {(frame.line or '').strip()})"


def problem_source(problem: str | None) -> BuiltinProblem | ProblemFile:
    """The source for `atrgen build [PROBLEM]`: a built-in name, or an existing Python file."""
    if problem is None:
        return _BUILTIN[DEFAULT_PROBLEM]
    if problem in _BUILTIN:
        return _BUILTIN[problem]
    path = Path(problem)
    if path.is_file():
        return ProblemFile(path)
    if path.suffix == ".py" or len(path.parts) > 1:
        raise ConfigError(
            f"PROBLEM: got {problem!r}, which does not exist; expected an existing Python file "
            f"defining problem() or a built-in problem ({', '.join(sorted(_BUILTIN))})"
        )
    raise ConfigError(
        f"PROBLEM: got {problem!r}, expected a built-in problem ({', '.join(sorted(_BUILTIN))}) "
        f"or an existing Python file defining problem()"
    )
