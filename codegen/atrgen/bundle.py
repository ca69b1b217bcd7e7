"""The deployment bundle: one .tar.gz to copy to the robot with the server, a systemd unit, the
crate's manifest and a README that says how to install and check it.

The archive is reproducible: members in a fixed order, fixed mtime/owner/mode, gzip without a
timestamp or file name, so the same binary and settings give the same bytes.
"""

from __future__ import annotations

import gzip
import io
import ipaddress
import os
import re
import tarfile
from dataclasses import dataclass
from pathlib import Path

from atrgen.casadi_codegen import generated_banner
from atrgen.cross import ELF_MACHINES, KNOWN_TARGETS, elf_machine, host_triple, required_glibc
from atrgen.errors import ConfigError
from atrgen.settings import BuildSettings

__all__ = ["BundleSettings", "write_bundle", "systemd_unit", "bundle_readme", "INSTALL_DIR"]

INSTALL_DIR = "/usr/local/bin"
#: mtime of every member (1 Jan 2000): fixed so the archive's bytes depend on its contents only.
ARCHIVE_MTIME = 946684800
_HOST_RE = re.compile(r"^[A-Za-z0-9.:\-\[\]%]+$")


@dataclass(frozen=True)
class BundleSettings:
    """How the bundled service runs on the robot."""

    host: str = "127.0.0.1"
    port: int = 8333
    log_level: str = "info"

    def __post_init__(self) -> None:
        if not isinstance(self.host, str) or not _HOST_RE.match(self.host):
            raise ConfigError(f"--host: got {self.host!r}, expected an IP address or host name (e.g. 127.0.0.1)")
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 1 <= self.port <= 65535:
            raise ConfigError(f"--port: got {self.port!r}, expected a port in 1..65535 for a service")
        if self.log_level not in ("error", "warn", "info", "debug"):
            raise ConfigError(f"--log-level: got {self.log_level!r}, expected error, warn, info or debug")

    @property
    def loopback(self) -> bool:
        """True when only programs on the robot itself can connect."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host.strip("[]")).is_loopback
        except ValueError:
            return False


def _service_name(name: str) -> str:
    return f"{name}-server"


def systemd_unit(name: str, bundle: BundleSettings, description: str) -> str:
    """A hardened unit: unprivileged dynamic user, read-only system, no new privileges, restart on failure."""
    exe = f"{INSTALL_DIR}/{name}-server"
    lines = [
        generated_banner("#").rstrip("\n"),
        "[Unit]",
        f"Description={description} (atrgen solver server on {bundle.host}:{bundle.port})",
        # loopback exists before the network; another address needs the network up
        "After=network.target" if bundle.loopback else "After=network-online.target",
    ]
    if not bundle.loopback:
        lines.append("Wants=network-online.target")
    lines += [
        "",
        "[Service]",
        "Type=simple",
        f"ExecStart={exe} --host {bundle.host} --port {bundle.port} --log-level {bundle.log_level}",
        "Restart=on-failure",
        "RestartSec=2",
        "# unprivileged: a user made up for the service, no capabilities, no way to gain any",
        "DynamicUser=yes",
        "NoNewPrivileges=yes",
        "CapabilityBoundingSet=",
        "AmbientCapabilities=",
        "# the server writes nothing: the whole file system is read-only for it",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "PrivateDevices=yes",
        "ProtectKernelTunables=yes",
        "ProtectKernelModules=yes",
        "ProtectKernelLogs=yes",
        "ProtectControlGroups=yes",
        "ProtectClock=yes",
        "ProtectHostname=yes",
        "ProtectProc=invisible",
        "ProcSubset=pid",
        "RestrictAddressFamilies=AF_INET AF_INET6 AF_UNIX",
        "RestrictNamespaces=yes",
        "RestrictRealtime=yes",
        "RestrictSUIDSGID=yes",
        "LockPersonality=yes",
        "MemoryDenyWriteExecute=yes",
        "RemoveIPC=yes",
        "PrivateUsers=yes",
        "SystemCallArchitectures=native",
        "SystemCallFilter=@system-service",
        "SystemCallFilter=~@privileged @resources",
        "SystemCallErrorNumber=EPERM",
        "UMask=0077",
        "# the server bounds requests and connections itself; these bound the process as a whole",
        "MemoryMax=512M",
        "TasksMax=128",
    ]
    if bundle.loopback:
        lines += ["# only the robot itself may talk to it", "IPAddressAllow=localhost", "IPAddressDeny=any"]
    lines += ["", "[Install]", "WantedBy=multi-user.target", ""]
    return "\n".join(lines)


def _arch_text(triple: str, binary: Path) -> str:
    t = KNOWN_TARGETS.get(triple)
    if t is not None:
        return f"{triple} ({t.boards})"
    machine = elf_machine(binary)
    return f"{triple} ({ELF_MACHINES.get(machine or -1, 'ELF machine ' + str(machine))})"


def bundle_readme(
    name: str, triple: str, binary: Path, build: BuildSettings, bundle: BundleSettings, folder: str
) -> str:
    """Install and check instructions for the person at the robot."""
    service = _service_name(name)
    glibc = required_glibc(binary)
    if glibc is None:
        libc = "It is linked statically: it needs no C library on the board and runs on any Linux of this architecture."
    else:
        libc = (
            f"It is linked dynamically against glibc and needs glibc >= {glibc} on the board (`ldd --version`; "
            "Raspberry Pi OS Bookworm, Debian 12, Ubuntu 22.04 / JetPack 6 and newer have it). For an older "
            "system build with `atrgen build --target ... --static --bundle`."
        )
    if bundle.loopback:
        exposure = (
            f"The server listens on {bundle.host}:{bundle.port} only: programs on the robot can reach it, "
            "nothing on the network can (the unit also denies every other IP address)."
        )
    else:
        exposure = (
            (
                f"The server listens on {bundle.host}:{bundle.port}. **Every machine that can reach this address "
                "can use it**: the protocol has no authentication or encryption, any client can make it solve "
                '(and use CPU time the controller needs) and `{{"Kill": 1}}` stops it (exit code 0, so systemd '
                "does not restart it). Bind 127.0.0.1 (the default) unless another computer must call the "
                "solver, and then allow only that computer in a firewall."
            )
            .replace("{{", "{")
            .replace("}}", "}")
        )
    return f"""# {name} solver server for {triple}

{generated_banner("").strip()}

Contents of `{folder}/`:

- `{name}-server` — the solver server for {_arch_text(triple, binary)}, {build.profile} build.
  {libc}
- `{service}.service` — a systemd unit: runs the server as an unprivileged dynamic user with a read-only
  file system and no way to gain privileges, restarts it when it fails.
- `atrgen.json` — the manifest of the crate it was built from (problem, dimensions, solver settings, hashes).

{exposure}

## Install

```sh
scp {folder}.tar.gz robot:            # from the development machine
ssh robot
tar xzf {folder}.tar.gz && cd {folder}
sudo install -m 0755 {name}-server {INSTALL_DIR}/{name}-server
sudo install -m 0644 {service}.service /etc/systemd/system/{service}.service
sudo systemctl daemon-reload
sudo systemctl enable --now {service}.service
```

## Check

```sh
systemctl status {service}.service            # active (running)
journalctl -u {service}.service -n 20         # "listening on {bundle.host}:{bundle.port}"
# Ping from the robot (bash; one request line, one reply line): prints {{"Pong":1}}
exec 3<>/dev/tcp/{"127.0.0.1" if bundle.loopback else bundle.host}/{bundle.port}; echo '{{"Ping":1}}' >&3; head -n 1 <&3; exec 3<&-
```

Before installing, `./{name}-server --port 0` in this folder must print `listening on 127.0.0.1:PORT`
(Ctrl-C stops it); `Exec format error` means the binary is for another architecture.

To remove it: `sudo systemctl disable --now {service}.service`, then delete the two installed files.
"""


def _member(name: str, data: bytes, mode: int) -> tuple[tarfile.TarInfo, io.BytesIO]:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = mode
    info.mtime = ARCHIVE_MTIME
    info.uid = info.gid = 0
    info.uname = info.gname = "root"
    return info, io.BytesIO(data)


def write_bundle(crate_dir: Path, binary: Path, build: BuildSettings, bundle: BundleSettings) -> Path:
    """Write DIR/dist/NAME-server-TRIPLE[-static].tar.gz and return its path."""
    triple = build.target or host_triple() or "native"
    folder = f"{build.name}-server-{triple}" + ("-static" if build.static else "")
    crate_dir = Path(crate_dir)
    manifest = (crate_dir / "atrgen.json").read_bytes()
    description = f"{build.name} NMPC solver"
    members = [
        _member(
            f"{folder}/README.md",
            bundle_readme(build.name, triple, binary, build, bundle, folder).encode("utf-8"),
            0o644,
        ),
        _member(f"{folder}/atrgen.json", manifest, 0o644),
        _member(f"{folder}/{build.name}-server", Path(binary).read_bytes(), 0o755),
        _member(
            f"{folder}/{_service_name(build.name)}.service",
            systemd_unit(build.name, bundle, description).encode("utf-8"),
            0o644,
        ),
    ]
    archive = crate_dir / "dist" / f"{folder}.tar.gz"
    archive.parent.mkdir(parents=True, exist_ok=True)
    tmp = archive.with_name(archive.name + ".tmp")
    with open(tmp, "wb") as raw:
        with gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
            with tarfile.open(fileobj=gz, mode="w", format=tarfile.USTAR_FORMAT) as tar:
                dir_info = tarfile.TarInfo(folder)
                dir_info.type, dir_info.mode, dir_info.mtime = tarfile.DIRTYPE, 0o755, ARCHIVE_MTIME
                dir_info.uname = dir_info.gname = "root"
                tar.addfile(dir_info)
                for info, data in members:
                    tar.addfile(info, data)
    os.replace(tmp, archive)
    return archive
