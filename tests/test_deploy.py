"""Deploying on the robot: cross builds for the ARM boards, run under qemu-user against the native
server, the deployment bundle, and the crate's declared rust-version.

The cross toolchain comes from Debian's packages (`.ci/install-cross.sh`, run by `.ci/run`). Without
it the end-to-end tests are skipped on a laptop, saying how to enable them, and fail in CI (CI=true).
"""

from __future__ import annotations

import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
from pathlib import Path

import numpy as np
import pytest
import toml
from click.testing import CliRunner

from atrgen import cross
from atrgen.build import prepare_toolchain, server_binary_path
from atrgen.bundle import BundleSettings, write_bundle
from atrgen.cli import atrgen
from atrgen.client import SolverClient, SolverServer, find_server_binary, parse_listening_line
from atrgen.errors import ConfigError, SolverError
from atrgen.render import render_crate
from atrgen.settings import BuildSettings

AARCH64, ARMV7 = "aarch64-unknown-linux-gnu", "armv7-unknown-linux-gnueabihf"
ENABLE = "run `sudo bash .ci/install-cross.sh` (Debian/Ubuntu) to install the cross toolchain and enable them"


def _formation_crate_files(**build: object) -> dict[str, bytes]:
    from atrgen.formation import FormationConfig, formation_problem

    cfg = FormationConfig()
    return render_crate(formation_problem(cfg), BuildSettings(out_dir=Path("unused"), **build), cfg.solver).files


# -- the crate's cargo configuration -----------------------------------------------------------------


def test_crate_config_names_each_targets_linker_and_c_compiler() -> None:
    config = toml.loads(_formation_crate_files()[".cargo/config.toml"].decode())
    assert config["target"][AARCH64]["linker"] == "aarch64-linux-gnu-gcc"
    assert config["target"][ARMV7]["linker"] == "arm-linux-gnueabihf-gcc"
    assert config["env"]["CC_aarch64_unknown_linux_gnu"] == "aarch64-linux-gnu-gcc"
    assert config["env"]["CC_armv7_unknown_linux_gnueabihf"] == "arm-linux-gnueabihf-gcc"
    assert "source" not in config  # crates.io itself unless --vendor
    vendored = toml.loads(_formation_crate_files(vendor=True)[".cargo/config.toml"].decode())
    assert vendored["source"]["crates-io"]["replace-with"] == "vendored-sources"
    assert vendored["target"] == config["target"]


def test_foreign_binaries_go_to_their_own_folder(tmp_path: Path) -> None:
    host = cross.host_triple()
    assert server_binary_path(tmp_path, "atr", None) == tmp_path / "bin" / "atr-server"
    assert server_binary_path(tmp_path, "atr", host) == tmp_path / "bin" / "atr-server"
    assert server_binary_path(tmp_path, "atr", AARCH64) == tmp_path / "bin" / AARCH64 / "atr-server"


def _fake_elf(path: Path, machine: int) -> Path:
    """The 20 bytes of an ELF header that say which machine a file is for."""
    path.write_bytes(b"\x7fELF\x02\x01\x01" + bytes(9) + (2).to_bytes(2, "little") + machine.to_bytes(2, "little"))
    path.chmod(0o755)
    return path


def test_serve_refuses_a_binary_for_another_machine(tmp_path: Path) -> None:
    here = cross.elf_machine(Path(sys.executable).resolve())
    foreign = 40 if here == 183 else 183
    arm = _fake_elf(tmp_path / "atr-server", foreign)
    assert cross.elf_machine(arm) == foreign
    with pytest.raises(
        ConfigError,
        match=rf"built for {cross.ELF_MACHINES[foreign]}, this machine is "
        rf"{cross.ELF_MACHINES[here]}: copy it to the robot",
    ):
        find_server_binary(arm)
    # a crate whose only build is a cross build has no server for `atrgen serve` / `sim`
    crate = tmp_path / "crate"
    (crate / "bin" / AARCH64).mkdir(parents=True)
    _fake_elf(crate / "bin" / AARCH64 / "atr-server", foreign)
    with pytest.raises(ConfigError, match=r"no built server in"):
        find_server_binary(crate)


# -- a missing piece of the toolchain is named before cargo runs ------------------------------------------


def _build_output(tmp_path: Path, *args: str) -> tuple[int, str]:
    result = CliRunner().invoke(atrgen, ["build", "--out", str(tmp_path / "c"), *args])
    return result.exit_code, result.output


def test_missing_cross_compiler_names_the_debian_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_which = shutil.which
    monkeypatch.setattr(
        cross.shutil, "which", lambda name: None if name.endswith("linux-gnu-gcc") else real_which(name)
    )
    monkeypatch.setattr(cross, "_has_std", lambda rustc, triple: True)
    monkeypatch.delenv(cross.linker_env_var(AARCH64), raising=False)
    code, out = _build_output(tmp_path, "--target", AARCH64)
    assert code == 2, out
    assert "the C cross compiler 'aarch64-linux-gnu-gcc' is not on PATH" in out
    assert "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross" in out
    assert "Compiling" not in out


def test_missing_c_library_names_the_debian_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cross.shutil, "which", lambda name: f"/usr/bin/{name}")
    monkeypatch.setattr(cross, "_run", lambda cmd: "libc.a\n" if cmd[-1] == "-print-file-name=libc.a" else "/")
    with pytest.raises(
        ConfigError,
        match=r"finds no C library for the target \(libc.a is missing\); "
        r"`apt-get install libc6-dev-armhf-cross`",
    ):
        cross.check_c_toolchain(ARMV7, static=True)


def test_missing_rust_std_names_rustup_and_the_debian_packages(
    monkeypatch: pytest.MonkeyPatch, require_cargo: str
) -> None:
    monkeypatch.setattr(cross, "_has_std", lambda rustc, triple: triple != ARMV7)
    with pytest.raises(ConfigError) as info:
        cross.find_rust_toolchain(ARMV7)
    text = str(info.value)
    assert f"--target: got '{ARMV7}', expected an installed target" in text
    assert f"rustup target add {ARMV7}" in text
    assert "dpkg --add-architecture armhf" in text and "libstd-rust-web-dev:armhf" in text


def test_unknown_target_without_a_linker_says_which_variable_to_set(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(cross.linker_env_var("riscv64gc-unknown-linux-gnu"), raising=False)
    with pytest.raises(ConfigError, match=r"set CARGO_TARGET_RISCV64GC_UNKNOWN_LINUX_GNU_LINKER=<its gcc>"):
        cross.check_c_toolchain("riscv64gc-unknown-linux-gnu")


# -- the bundle -----------------------------------------------------------------------------------------


def _bundle(tmp_path: Path, host: str = "127.0.0.1", static: bool = False) -> Path:
    crate = tmp_path / "crate"
    crate.mkdir(exist_ok=True)
    (crate / "atrgen.json").write_text('{"name": "atr_formation"}\n')
    binary = Path(shutil.which("true") or "/bin/true")
    build = BuildSettings(out_dir=crate, target=AARCH64, static=static)
    return write_bundle(crate, binary, build, BundleSettings(host=host))


def _members(archive: Path) -> dict[str, tarfile.TarInfo]:
    with tarfile.open(archive) as tar:
        return {m.name: m for m in tar.getmembers()}


def _read(archive: Path, name: str) -> str:
    with tarfile.open(archive) as tar:
        f = tar.extractfile(name)
        assert f is not None
        return f.read().decode()


def test_bundle_is_one_reproducible_archive(tmp_path: Path) -> None:
    archive = _bundle(tmp_path)
    first = archive.read_bytes()
    os.utime(tmp_path / "crate" / "atrgen.json", (1, 1))
    assert _bundle(tmp_path).read_bytes() == first  # same inputs, same bytes (no timestamps, owners or names)
    assert first[4:8] == bytes(4)  # gzip header: no mtime
    folder = f"atr_formation-server-{AARCH64}"
    members = _members(archive)
    assert sorted(members) == [
        folder,
        f"{folder}/README.md",
        f"{folder}/atr_formation-server",
        f"{folder}/atr_formation-server.service",
        f"{folder}/atrgen.json",
    ]
    assert members[f"{folder}/atr_formation-server"].mode == 0o755
    assert all(m.uid == 0 and m.gid == 0 and m.mtime == members[folder].mtime for m in members.values())
    assert _read(archive, f"{folder}/atrgen.json") == '{"name": "atr_formation"}\n'


def test_bundle_unit_is_hardened_and_binds_loopback(tmp_path: Path) -> None:
    archive = _bundle(tmp_path)
    folder = f"atr_formation-server-{AARCH64}"
    unit = _read(archive, f"{folder}/atr_formation-server.service")
    for line in (
        "Restart=on-failure",
        "DynamicUser=yes",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "CapabilityBoundingSet=",
        "IPAddressDeny=any",
        "ExecStart=/usr/local/bin/atr_formation-server --host 127.0.0.1 --port 8333 --log-level info",
    ):
        assert line in unit.splitlines(), line
    readme = _read(archive, f"{folder}/README.md")
    assert "sudo systemctl enable --now atr_formation-server.service" in readme
    assert "echo '{\"Ping\":1}'" in readme and "nothing on the network can" in readme
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        if os.environ.get("CI") == "true":
            pytest.fail("systemd-analyze is missing in CI (.ci/install-cross.sh installs systemd)")
        pytest.skip(f"systemd-analyze not installed: the unit's exposure score is not checked; {ENABLE}")
    unit_file = tmp_path / "atr_formation-server.service"
    unit_file.write_text(unit)
    out = subprocess.run(
        [analyze, "security", "--offline=yes", "--threshold=20", str(unit_file)], capture_output=True, text=True
    )
    score = re.search(r"Overall exposure level for \S+: ([0-9.]+) (\w+)", out.stdout)
    assert out.returncode == 0 and score, out.stdout + out.stderr
    assert float(score.group(1)) <= 2.0 and score.group(2) == "OK", score.group(0)


def test_bundle_for_another_host_says_what_it_exposes(tmp_path: Path) -> None:
    archive = _bundle(tmp_path, host="0.0.0.0")
    folder = f"atr_formation-server-{AARCH64}"
    unit = _read(archive, f"{folder}/atr_formation-server.service")
    assert "--host 0.0.0.0" in unit and "IPAddressDeny=any" not in unit
    readme = _read(archive, f"{folder}/README.md")
    assert "Every machine that can reach this address" in readme and "no authentication" in readme
    with pytest.raises(ConfigError, match=r"--host: got 'a b', expected an IP address"):
        BundleSettings(host="a b")
    with pytest.raises(ConfigError, match=r"--port: got 0, expected a port in 1..65535"):
        BundleSettings(port=0)


def test_bundle_options_need_bundle_and_a_build(tmp_path: Path) -> None:
    code, out = _build_output(tmp_path, "--no-build", "--host", "0.0.0.0")
    assert code == 2 and "--host: got '0.0.0.0', but it is only used with --bundle" in out
    code, out = _build_output(tmp_path, "--no-build", "--bundle")
    assert code == 2 and "--bundle: needs the built server; drop --no-build" in out


# -- rust-version ---------------------------------------------------------------------------------------


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(n) for n in text.split("."))


@pytest.mark.cargo
def test_declared_rust_version_covers_the_locked_dependencies(atr_formation_crate: Path, require_cargo: str) -> None:
    """The crate's rust-version is at least every locked dependency's; where rustup has a toolchain of
    exactly that version, the crate also builds with it (the code's own minimum)."""
    declared = toml.loads((atr_formation_crate / "Cargo.toml").read_text())["package"]["rust-version"]
    # Not --offline: cargo metadata reads every locked package, also those of the optional `python` feature
    # (PyO3, numpy), which a default build never downloads -- as the builds do, it asks crates.io.
    meta = json.loads(
        subprocess.run(
            [
                require_cargo,
                "metadata",
                "--format-version",
                "1",
                "--manifest-path",
                str(atr_formation_crate / "Cargo.toml"),
            ],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    # The default build's packages: those reachable from the crate in the resolve graph, whose edges are the
    # enabled dependencies (the `python` feature's are not, and need Rust 1.85: `atrgen build --python`).
    edges = {n["id"]: [d["pkg"] for d in n["deps"]] for n in meta["resolve"]["nodes"]}
    reachable, todo = set(), [meta["resolve"]["root"]]
    while todo:
        node = todo.pop()
        if node not in reachable:
            reachable.add(node)
            todo.extend(edges.get(node, []))
    assert not any(p["name"] == "pyo3" for p in meta["packages"] if p["id"] in reachable)
    needed = {p["name"]: p["rust_version"] for p in meta["packages"] if p.get("rust_version") and p["id"] in reachable}
    assert {"serde", "serde_json", "cc"} <= set(needed)
    newest = max(needed.items(), key=lambda kv: _version(kv[1]))
    assert _version(declared) >= _version(newest[1]), f"rust-version {declared} < {newest[0]}'s {newest[1]}"
    rustup = shutil.which("rustup")
    toolchains = subprocess.run([rustup, "toolchain", "list"], capture_output=True, text=True).stdout if rustup else ""
    if any(line.startswith(f"{declared}-") for line in toolchains.splitlines()):
        subprocess.run(
            [
                require_cargo,
                f"+{declared}",
                "check",
                "--release",
                "--quiet",
                "--manifest-path",
                str(atr_formation_crate / "Cargo.toml"),
            ],
            check=True,
        )


# -- end to end: cross build, qemu, compare with the native server ----------------------------------------


def _require_cross(triple: str, static: bool) -> None:
    """Skip (laptop) or fail (CI) when the cross toolchain or qemu for `triple` is missing."""
    try:
        prepare_toolchain(BuildSettings(target=triple, static=static))
        if shutil.which(cross.KNOWN_TARGETS[triple].qemu) is None:
            raise ConfigError(f"{cross.KNOWN_TARGETS[triple].qemu} not found (apt-get install qemu-user)")
    except ConfigError as err:
        if os.environ.get("CI") == "true":
            pytest.fail(f"the cross build for {triple} must run in CI: {err}")
        pytest.skip(f"cross build for {triple} skipped: {err} -- {ENABLE}")


def _case2_workload(count: int) -> np.ndarray:
    """`count` consecutive steps of the thesis's case-2 S-curve, the estimate off by a few millimetres."""
    from atrgen.formation import pack_parameters
    from atrgen.sim.trajectories import thesis_case

    traj = thesis_case(2)
    rng = np.random.default_rng(12)
    rows = []
    for k in range(600, 600 + count):
        xref, uref = traj.window(k, 10)
        rows.append(pack_parameters(xref[0] + rng.normal(scale=[2e-3, 2e-3, 5e-3, 2e-3, 2e-3, 5e-3]), xref, uref))
    return np.array(rows)


class _Emulated:
    """The cross-built server under qemu-user on port 0."""

    def __init__(self, command: list[str]) -> None:
        self.proc = subprocess.Popen(
            command + ["--port", "0", "--log-level", "warn"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        lines: queue.Queue[bytes] = queue.Queue()
        assert self.proc.stdout is not None
        threading.Thread(target=lambda: lines.put(self.proc.stdout.readline()), daemon=True).start()
        try:
            first = lines.get(timeout=120).decode()
        except queue.Empty:
            self.proc.kill()
            raise AssertionError("the emulated server printed no `listening on` line in 120 s") from None
        self.host, self.port = parse_listening_line(first.strip())

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)  # qemu-user passes it on to the server
        try:
            return self.proc.wait(timeout=60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()


@pytest.mark.cargo
@pytest.mark.parametrize("triple,static", [(AARCH64, False), (ARMV7, True)], ids=["aarch64", "armv7-static"])
def test_cross_built_server_matches_native_under_qemu(
    triple: str, static: bool, tmp_path: Path, atr_formation_crate: Path, require_cargo: str
) -> None:
    _require_cross(triple, static)
    target = cross.KNOWN_TARGETS[triple]
    out = tmp_path / "atr_formation"
    args = ["build", "--out", str(out), "--target", triple, "--bundle"] + (["--static"] if static else ["--vendor"])
    result = CliRunner().invoke(atrgen, args)
    assert result.exit_code == 0, result.output
    binary = out / "bin" / triple / "atr_formation-server"
    assert f"server: {binary}" in result.output
    assert not (out / "bin" / "atr_formation-server").exists()  # the host's place stays the host's
    assert cross.elf_machine(binary) == target.elf_machine

    data = binary.read_bytes()
    suffix = "-static" if static else ""
    archive = out / "dist" / f"atr_formation-server-{triple}{suffix}.tar.gz"
    folder = f"atr_formation-server-{triple}{suffix}"
    with tarfile.open(archive) as tar:
        packed = tar.extractfile(f"{folder}/atr_formation-server")
        assert packed is not None and packed.read() == data
    readme = _read(archive, f"{folder}/README.md")
    glibc = cross.required_glibc(binary)
    if static:
        assert glibc is None and cross.elf_interpreter(binary) is None  # no loader, no C library on the board
        assert "linked statically" in readme
        command = [target.qemu, str(binary)]  # no -L: nothing to load
    else:
        assert cross.elf_interpreter(binary) == "/lib/ld-linux-aarch64.so.1"
        assert glibc is not None and _version(glibc) <= (2, 34), glibc
        assert f"needs glibc >= {glibc}" in readme
        command = cross.qemu_command(triple, binary)
        # the vendored folder builds by hand too, offline, with the linker from its own .cargo/config.toml
        toolchain = prepare_toolchain(BuildSettings(target=triple))
        assert toolchain is not None
        subprocess.run(
            [toolchain.cargo, "build", "--release", "--quiet", "--offline", "--target", triple],
            cwd=out,
            env={**os.environ, **toolchain.env},
            check=True,
            timeout=1200,
        )

    params = _case2_workload(24)
    emulated = _Emulated(command)
    try:
        with (
            SolverServer(atr_formation_crate) as native,
            native.client(timeout=30.0) as here,
            SolverClient(emulated.host, emulated.port, timeout=120.0) as there,
        ):
            assert there.ping()
            worst = 0.0
            for p in params:  # one connection each: warm starts chain the same way on both
                a, b = here.solve(p), there.solve(p)
                assert a.exit_status == b.exit_status
                worst = max(worst, float(np.max(np.abs(a.solution - b.solution))))
            assert worst <= 1e-8, worst
            with pytest.raises(SolverError) as info:
                there.request({"Run": {"parameter": [0.0] * 5}})
            assert info.value.code == 3003 and "expected 112" in info.value.message
            assert there.ping()  # an error leaves the connection usable
    finally:
        code = emulated.stop()
    assert code == 0, emulated.proc.stderr.read().decode() if emulated.proc.stderr else code
