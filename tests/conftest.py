"""Shared fixtures. Crates are built once per session into pytest tmp dirs, with one shared
CARGO_TARGET_DIR (default `<repo>/target`) so dependencies compile once per machine."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Before any test spawns cargo: one target dir for the runtime and every generated crate.
os.environ.setdefault("CARGO_TARGET_DIR", str(REPO / "target"))


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The atrgen source checkout."""
    return REPO


@pytest.fixture(scope="session")
def cargo_target_dir() -> Path:
    """The shared cargo target directory."""
    return Path(os.environ["CARGO_TARGET_DIR"])


@pytest.fixture(scope="session")
def require_cargo() -> str:
    """Path of cargo; integration tests fail loudly (not skip) when it is missing."""
    cargo = shutil.which("cargo")
    if cargo is None:
        pytest.fail("cargo is not on PATH; integration tests (marked `cargo`) need a Rust toolchain")
    return cargo


@pytest.fixture(scope="session")
def atr_formation_crate(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    """The two-ATR solver crate, built (release) once per session; its server is `bin/atr_formation-server`."""
    from atrgen.build import build_spec
    from atrgen.formation import FormationConfig
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    # as `atrgen build` (and `atrgen sim`) make it: an `atrgen sim` on a link to it finds it up to date
    spec = formation_spec(FormationConfig())
    out = tmp_path_factory.mktemp("crates") / "atr_formation"
    result = build_spec(spec, BuildSettings(name="atr_formation", out_dir=out))
    assert result.binary is not None and result.binary.is_file()
    return out


@pytest.fixture(scope="session")
def atr_formation_gauss_newton_crate(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    """The two-ATR crate with `[solver] gauss_newton = true` (PANOC along the Gauss–Newton direction)."""
    from atrgen.build import build_spec
    from atrgen.formation import FormationConfig, formation_solver_settings
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    spec = formation_spec(FormationConfig(solver=formation_solver_settings(gauss_newton=True)))
    out = tmp_path_factory.mktemp("crates") / "atr_gauss_newton"
    result = build_spec(spec, BuildSettings(name="atr_gauss_newton", out_dir=out))
    assert result.binary is not None and result.binary.is_file()
    return out


@pytest.fixture(scope="session")
def atr_formation_python(atr_formation_crate: Path) -> Path:
    """`atr_formation_crate` with its Python extension built too (`atrgen build --python`), once per session."""
    from atrgen.build import build_spec
    from atrgen.formation import FormationConfig
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    spec = formation_spec(FormationConfig())
    result = build_spec(spec, BuildSettings(name="atr_formation", out_dir=atr_formation_crate), python=True)
    assert result.extension is not None and result.extension.is_file()
    return atr_formation_crate


@pytest.fixture(scope="session")
def case3_workdir(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    """A working directory holding case 3's crate where `atrgen sim --case 3` and `atrgen campaign` look for it
    (generated/atr_fleet3, `atrgen.sim.fleet.CASE3_CRATE`), built with its server and Python extension once per
    session; the CLI finds it up to date there."""
    from atrgen.build import build_spec
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings
    from atrgen.sim.fleet import CASE3_CRATE, CASE3_NAME, case3_config

    workdir = tmp_path_factory.mktemp("case3")
    spec = formation_spec(case3_config())
    result = build_spec(spec, BuildSettings(name=CASE3_NAME, out_dir=workdir / CASE3_CRATE), python=True)
    assert result.binary is not None and result.extension is not None
    return workdir
