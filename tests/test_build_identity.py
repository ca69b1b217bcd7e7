"""Two generated crates with the same name but different inputs, built into one shared CARGO_TARGET_DIR.

cargo names a root path package's build outputs (fingerprint, deps/) after its name, version and path
relative to its own workspace root -- the same for two crates with the same name in two directories --
so unless the generated package identity depends on the inputs, building the second crate can be
reported fresh and hand over the first one's binary. Each `DIR/bin/NAME-server` must be its own.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from atrgen import render as render_mod
from atrgen.build import build_crate, server_binary_path
from atrgen.client import SolverServer
from atrgen.errors import SolverError
from atrgen.formation import FormationConfig, formation_problem
from atrgen.render import read_manifest, render_crate
from atrgen.settings import BuildSettings

NAME = "itest_same_name"


def _expected_parameter_length(binary: Path) -> int:
    """The n_p the server itself checks against: its 3003 reply to a 1-element parameter says it."""
    with SolverServer(binary) as server, server.client() as client:
        with pytest.raises(SolverError) as err:
            client.request({"Run": {"parameter": [0.0]}})
    assert err.value.code == 3003, err.value
    match = re.fullmatch(r"wrong length of parameter: provided 1, expected (\d+)", err.value.message)
    assert match, err.value.message
    return int(match.group(1))


def _versions(n: int, name: str = NAME) -> tuple[str, str]:
    """(crate version, runtime copy version) of the rendered formation crate with horizon n."""
    files = render_crate(formation_problem(FormationConfig(N=n)), BuildSettings(name=name, out_dir=Path("x"))).files
    found = [
        re.search(r'^version = "([^"]+)"$', files[rel].decode(), re.MULTILINE)
        for rel in ("Cargo.toml", "runtime/Cargo.toml")
    ]
    assert all(found), found
    return found[0].group(1), found[1].group(1)


def test_package_versions_carry_a_hash_of_the_packages_own_files(monkeypatch: pytest.MonkeyPatch) -> None:
    """Same inputs, same version (reproducible); another N, another crate version but the same runtime
    version (the runtime is not recompiled); other runtime sources, another runtime version."""
    crate3, runtime3 = _versions(3)
    assert re.fullmatch(r"0\.1\.0\+[0-9a-f]{12}", crate3) and re.fullmatch(r"0\.1\.0\+[0-9a-f]{12}", runtime3)
    assert _versions(3) == (crate3, runtime3)
    crate4, runtime4 = _versions(4)
    assert crate4 != crate3 and runtime4 == runtime3
    original = render_mod.runtime_files

    def changed() -> list[tuple[str, bytes]]:
        return [(rel, data + b"// changed\n" if rel == "src/lib.rs" else data) for rel, data in original()]

    monkeypatch.setattr(render_mod, "runtime_files", changed)
    crate3_changed, runtime3_changed = _versions(3)
    assert runtime3_changed != runtime3 and crate3_changed != crate3


@pytest.mark.cargo
def test_same_name_different_inputs_each_get_their_own_binary(tmp_path: Path, require_cargo: str) -> None:
    """A (N=3) and B (N=4) generated first, then built alternately A, B, A, B (forcing cargo each time)."""
    crates = {}
    for n in (3, 4):
        cfg = FormationConfig(N=n)
        settings = BuildSettings(name=NAME, out_dir=tmp_path / f"n{n}" / NAME)
        crates[n] = (formation_problem(cfg), settings, cfg.solver, cfg.n_parameters)
    # Both generated before either is built: B's sources are then older than A's build outputs, the
    # case where cargo used to call B fresh (it only compares mtimes with the dep-info of "its" unit).
    for problem, settings, solver, _ in crates.values():
        build_crate(problem, settings, solver, no_build=True)
    for n in (3, 4, 3, 4):
        problem, settings, solver, n_p = crates[n]
        binary = server_binary_path(settings.out_dir, NAME)
        binary.unlink(missing_ok=True)  # so that build_crate asks cargo again instead of skipping
        result = build_crate(problem, settings, solver)
        assert result.binary == binary and not result.skipped
        assert read_manifest(settings.out_dir)["dimensions"]["n_p"] == n_p
        assert _expected_parameter_length(binary) == n_p, f"N={n}: {binary} is another crate's server"
