"""Cross-compiling the server for the robot's board: what a target needs and where to find it.

A cross build needs three things besides cargo: the target's C compiler (it links the binary and
compiles the CasADi C code through the `cc` crate), the target's C library, and a Rust standard
library for the target that matches the compiler exactly. Each is checked here before cargo runs,
so a missing one is reported as the package to install instead of cargo's linker errors.

The Rust side: rustup's toolchain is used when it has the target; otherwise a Debian Rust
(`rustc-web`, `cargo-web`, `libstd-rust-web-dev:ARCH`) whose sysroot has it, with cargo told to
use that rustc (RUSTC), since a standard library only works with the compiler it was built by.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from atrgen.errors import ConfigError

__all__ = [
    "CrossTarget",
    "KNOWN_TARGETS",
    "RustToolchain",
    "cargo_config",
    "check_c_toolchain",
    "elf_interpreter",
    "elf_machine",
    "find_rust_toolchain",
    "host_triple",
    "linker_env_var",
    "qemu_command",
    "required_glibc",
]


@dataclass(frozen=True)
class CrossTarget:
    """A board target atrgen can cross-build for with Debian's packages."""

    triple: str
    gcc: str  # the C cross compiler, also the linker
    gcc_package: str
    libc_package: str
    debian_arch: str  # dpkg architecture of `libstd-rust-web-dev:ARCH`
    qemu: str  # qemu-user emulator for tests
    sysroot: str  # the target's C library root (qemu's -L)
    elf_machine: int  # e_machine of the target's ELF files
    boards: str


KNOWN_TARGETS: dict[str, CrossTarget] = {
    t.triple: t
    for t in (
        CrossTarget(
            "aarch64-unknown-linux-gnu",
            "aarch64-linux-gnu-gcc",
            "gcc-aarch64-linux-gnu",
            "libc6-dev-arm64-cross",
            "arm64",
            "qemu-aarch64",
            "/usr/aarch64-linux-gnu",
            183,
            "64-bit ARM: Raspberry Pi 3/4/5 with a 64-bit OS, Jetson, most current boards",
        ),
        CrossTarget(
            "armv7-unknown-linux-gnueabihf",
            "arm-linux-gnueabihf-gcc",
            "gcc-arm-linux-gnueabihf",
            "libc6-dev-armhf-cross",
            "armhf",
            "qemu-arm",
            "/usr/arm-linux-gnueabihf",
            40,
            "32-bit ARMv7 with hard float: Raspberry Pi 2/3/4 with a 32-bit OS, BeagleBone",
        ),
    )
}

#: e_machine values of the hosts atrgen runs on (for "this binary is not for this machine" messages).
ELF_MACHINES = {3: "x86 (32-bit)", 40: "ARM (32-bit)", 62: "x86-64", 183: "AArch64", 243: "RISC-V"}


def linker_env_var(triple: str) -> str:
    """cargo's environment variable for the linker of `triple`."""
    return "CARGO_TARGET_" + re.sub(r"[^A-Za-z0-9]", "_", triple).upper() + "_LINKER"


_VENDOR_SECTION = """
# Offline builds: every dependency is read from vendor/ (written by `atrgen build --vendor`).
[source.crates-io]
replace-with = "vendored-sources"

[source.vendored-sources]
directory = "vendor"
"""


def cargo_config(banner: str, vendored: bool = False) -> str:
    """The crate's `.cargo/config.toml`: linker and C compiler of every known target (+ vendor/ source).

    In the crate itself, so `cargo build --target T` works in a copied or vendored folder as well.
    A native build on the board picks its own entry too: Debian's `gcc` package provides the
    triplet-named compiler (`aarch64-linux-gnu-gcc` on arm64) there. Environment variables the user
    sets (CC_<triple>, CARGO_TARGET_<TRIPLE>_LINKER) still win.
    """
    lines = [banner.rstrip("\n"), "# Cross builds: the linker and C compiler per target (Debian's cross packages).", ""]
    for t in KNOWN_TARGETS.values():
        lines += [f"[target.{t.triple}]  # apt-get install {t.gcc_package} {t.libc_package}", f'linker = "{t.gcc}"', ""]
    lines.append("[env]  # the C compiler the `cc` crate uses for the CasADi code")
    for t in KNOWN_TARGETS.values():
        lines.append(f'CC_{t.triple.replace("-", "_")} = "{t.gcc}"')
    lines.append("# no fused multiply-add in the C code: the board computes the same bits as an x86-64 laptop")
    for t in KNOWN_TARGETS.values():
        lines.append(f'CFLAGS_{t.triple.replace("-", "_")} = "-ffp-contract=off"')
    lines += [
        "",
        "# New dependency versions are chosen to fit the crate's rust-version (cargo >= 1.84).",
        "[resolver]",
        'incompatible-rust-versions = "fallback"',
        "",
    ]
    return "\n".join(lines) + (_VENDOR_SECTION if vendored else "")


def _run(cmd: list[str]) -> str | None:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None


@functools.lru_cache(maxsize=8)
def host_triple(rustc: str | None = None) -> str | None:
    """The host triple rustc reports (`rustc -vV`), or None without a working rustc."""
    rustc = rustc or os.environ.get("RUSTC") or shutil.which("rustc")
    out = _run([rustc, "-vV"]) if rustc else None
    match = re.search(r"^host: (\S+)$", out or "", re.MULTILINE)
    return match.group(1) if match else None


@dataclass(frozen=True)
class RustToolchain:
    """The cargo and rustc a build runs with; `env` is what cargo's environment needs for it."""

    cargo: str
    rustc: str
    version: str
    origin: str  # "default" (PATH / RUSTC) or the rustc path chosen for the target's standard library

    @property
    def env(self) -> dict[str, str]:
        return {} if self.origin == "default" else {"RUSTC": self.rustc}


def _has_std(rustc: str, triple: str) -> bool:
    sysroot = _run([rustc, "--print", "sysroot"])
    if not sysroot:
        return False
    lib = Path(sysroot.strip()) / "lib" / "rustlib" / triple / "lib"
    return lib.is_dir() and any(lib.glob("libstd-*.rlib"))


def _version(rustc: str) -> str:
    out = _run([rustc, "--version"]) or ""
    return out.split()[1] if len(out.split()) > 1 else "?"


#: Where a distribution's Rust lives next to rustup's (Debian's rustc-web installs /usr/bin/rustc).
SYSTEM_RUSTC = ["/usr/bin/rustc"]


def find_rust_toolchain(triple: str | None) -> RustToolchain | None:
    """A cargo + rustc pair whose rustc has the standard library for `triple` (None: the host).

    Returns None when there is no rustc at all (cargo's own error then says so). Raises ConfigError
    naming the install commands when no rustc has the target's standard library.
    """
    rustc = os.environ.get("RUSTC") or shutil.which("rustc")
    cargo = shutil.which("cargo")
    if not rustc or not cargo:
        return None
    default = RustToolchain(cargo, rustc, _version(rustc), "default")
    if triple is None or _has_std(rustc, triple):
        return default
    known = (_run([rustc, "--print", "target-list"]) or "").split()
    if known and triple not in known:
        raise ConfigError(f"--target: got {triple!r}, expected a Rust target triple (`rustc --print target-list`)")
    for candidate in SYSTEM_RUSTC:
        if os.environ.get("RUSTC") or not os.access(candidate, os.X_OK) or not _has_std(candidate, triple):
            continue
        sibling = Path(candidate).with_name("cargo")
        return RustToolchain(
            str(sibling) if os.access(sibling, os.X_OK) else cargo, candidate, _version(candidate), candidate
        )
    installed = _installed_targets(rustc)
    fix = f"run `rustup target add {triple}`"
    t = KNOWN_TARGETS.get(triple)
    if t is not None:
        fix += (
            f", or with Debian's packages alone: `dpkg --add-architecture {t.debian_arch} && apt-get update && "
            f"apt-get install rustc-web cargo-web libstd-rust-web-dev:{t.debian_arch}` (or .ci/install-cross.sh)"
        )
    raise ConfigError(
        f"--target: got {triple!r}, expected an installed target (Rust standard "
        f"libraries installed for {rustc}: {', '.join(installed) or 'none'}); {fix}"
    )


def _installed_targets(rustc: str) -> list[str]:
    sysroot = _run([rustc, "--print", "sysroot"])
    rustlib = Path(sysroot.strip()) / "lib" / "rustlib" if sysroot else None
    if rustlib is None or not rustlib.is_dir():
        return []
    return sorted(d.name for d in rustlib.iterdir() if any((d / "lib").glob("libstd-*.rlib")))


def _install_hint(t: CrossTarget) -> str:
    return f"`apt-get install {t.gcc_package} {t.libc_package}` (Debian/Ubuntu; or .ci/install-cross.sh)"


def check_c_toolchain(triple: str, static: bool = False) -> str | None:
    """Check the C cross compiler/linker and C library of `triple`; returns the linker, None if left to cargo.

    Raises ConfigError naming the Debian package when one is missing, or the environment variable to
    set for a target atrgen does not know.
    """
    t = KNOWN_TARGETS.get(triple)
    var = linker_env_var(triple)
    linker = os.environ.get(var) or (t.gcc if t else None)
    if linker is None:
        host = host_triple()
        if host is not None and triple.split("-")[0] == host.split("-")[0]:
            return None  # same architecture (e.g. a musl target): the host's linker can do it
        raise ConfigError(
            f"--target: got {triple!r}, a target atrgen knows no C cross compiler for (known: "
            f"{', '.join(KNOWN_TARGETS)}); set {var}=<its gcc> and CC_{triple.replace('-', '_')}"
        )
    path = shutil.which(linker)
    if path is None:
        where = f" (from {var})" if os.environ.get(var) else ""
        hint = _install_hint(t) if t else f"install it or set {var}"
        raise ConfigError(f"--target {triple}: the C cross compiler {linker!r}{where} is not on PATH; {hint}")
    wanted = ["crt1.o", "libc.so"] + (["libc.a"] if static else [])
    for name in wanted:
        found = (_run([path, f"-print-file-name={name}"]) or "").strip()
        if not os.path.isabs(found) or not os.path.exists(found):
            hint = f"`apt-get install {t.libc_package}`" if t else "install the target's C library"
            raise ConfigError(
                f"--target {triple}: {linker} finds no C library for the target ({name} is missing); {hint}"
            )
    return path


def qemu_command(triple: str, binary: Path) -> list[str]:
    """How to run a `triple` binary here under qemu-user (tests; no binfmt needed).

    LD_LIBRARY_PATH keeps the loader and the C library from the same package: with `-L` alone the
    loader comes from the cross sysroot but, once a libc6:ARCH is installed (libstd-rust-web-dev:ARCH
    pulls it in), ld.so.cache hands it that libc6's libc.so.6, a different build, and threads hang.
    """
    t = KNOWN_TARGETS[triple]
    return [t.qemu, "-L", t.sysroot, "-E", f"LD_LIBRARY_PATH={t.sysroot}/lib", str(binary)]


def elf_machine(path: Path) -> int | None:
    """e_machine of an ELF file (62 x86-64, 183 AArch64, 40 ARM), None if it is not ELF."""
    try:
        with open(path, "rb") as f:
            head = f.read(20)
    except OSError:
        return None
    if len(head) < 20 or head[:4] != b"\x7fELF":
        return None
    return int.from_bytes(head[18:20], "little" if head[5] == 1 else "big")


def elf_interpreter(path: Path) -> str | None:
    """The program loader an ELF executable names (PT_INTERP), None for a static one."""
    data = Path(path).read_bytes()
    wide = data[4] == 2
    order: Literal["little", "big"] = "little" if data[5] == 1 else "big"

    def word(at: int, size: int) -> int:
        return int.from_bytes(data[at : at + size], order)

    phoff, phentsize, phnum = (
        (word(32, 8), word(54, 2), word(56, 2)) if wide else (word(28, 4), word(42, 2), word(44, 2))
    )
    for k in range(phnum):
        header = phoff + k * phentsize
        if word(header, 4) == 3:  # PT_INTERP
            offset, size = (
                (word(header + 8, 8), word(header + 32, 8)) if wide else (word(header + 4, 4), word(header + 16, 4))
            )
            return data[offset : offset + size].rstrip(b"\0").decode()
    return None


def required_glibc(path: Path) -> str | None:
    """The newest GLIBC_x.y symbol version a dynamic binary asks for, None for a static one."""
    versions = {
        tuple(int(n) for n in m.split(b"."))
        for m in re.findall(rb"GLIBC_(2\.[0-9]+(?:\.[0-9]+)?)\x00", Path(path).read_bytes())
    }
    return ".".join(map(str, max(versions))) if versions else None
