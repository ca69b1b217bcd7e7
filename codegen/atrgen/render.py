"""Jinja templates + generated C + runtime sources -> the files of a standalone crate + `atrgen.json`.

Everything is computed in memory first (`render_crate` returns {relative path: bytes}), so the
output can be hashed, compared with what is on disk, and written only when it changed.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from dataclasses import dataclass
from importlib import resources

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable
else:  # Python 3.10
    from importlib.abc import Traversable
from pathlib import Path
from typing import Any

import jinja2

from atrgen import __version__
from atrgen.casadi_codegen import GeneratedC, generate_c, generated_banner
from atrgen.cross import cargo_config
from atrgen.errors import CodegenError, ConfigError
from atrgen.problem import Problem
from atrgen.settings import BuildSettings, SolverSettings
from atrgen.stage_model import gauss_newton_unavailable

__all__ = [
    "RenderedCrate",
    "render_crate",
    "write_crate",
    "MANIFEST",
    "read_manifest",
    "template_files",
    "runtime_files",
    "server_files",
    "python_files",
    "runtime_copy",
    "server_copy",
]

MANIFEST = "atrgen.json"
#: The generated crate's version; `render_crate` appends `+<IDENTITY_HEX hex digits of its files' hash>`.
CRATE_VERSION = "0.1.0"
IDENTITY_HEX = 12
_TEMPLATE_ROOT = "crate"


def _walk(root: Traversable, prefix: str = "") -> list[tuple[str, Traversable]]:
    """All files below `root` as (relative posix path, entry), sorted for determinism."""
    out: list[tuple[str, Traversable]] = []
    for entry in sorted(root.iterdir(), key=lambda e: e.name):
        rel = f"{prefix}{entry.name}"
        if entry.is_dir():
            if entry.name in {"__pycache__", "target"}:
                continue
            out.extend(_walk(entry, rel + "/"))
        else:
            out.append((rel, entry))
    return out


def _package_root(package: str, source_dir: str) -> Traversable:
    """The files of a data package; in an editable install of a source checkout, the source folder.

    (setuptools' editable finder cannot import a namespace sub-package such as `atrgen.runtime`,
    which has no `__init__.py` because it is a Rust crate.)
    """
    try:
        return resources.files(package)
    except ModuleNotFoundError:
        checkout = Path(__file__).resolve().parents[2] / source_dir
        if (checkout / "Cargo.toml").is_file() or (checkout / "__init__.py").is_file():
            return checkout
        raise CodegenError(f"package data {package} is missing from the atrgen installation") from None


def template_files() -> list[tuple[str, str]]:
    """(path relative to templates/crate, source) of every `.jinja` template of the crate."""
    root = _package_root("atrgen.templates", "templates") / _TEMPLATE_ROOT
    if not root.is_dir():
        raise CodegenError("the crate templates are missing from the atrgen package (atrgen.templates/crate)")
    return [(rel, e.read_text(encoding="utf-8")) for rel, e in _walk(root) if rel.endswith(".jinja")]


def _crate_sources(root: Traversable, what: str) -> list[tuple[str, bytes]]:
    """(relative path, bytes) of a crate's Cargo.toml, README.md (if any) and src/**/*.rs below `root`."""
    files = []
    for rel, e in _walk(root):
        if rel == "Cargo.toml" or rel == "README.md" or (rel.startswith("src/") and rel.endswith(".rs")):
            files.append((rel, e.read_bytes()))
    if not any(rel == "Cargo.toml" for rel, _ in files):
        raise CodegenError(f"the {what} sources are missing from the atrgen package ({what}/Cargo.toml)")
    return files


def runtime_files() -> list[tuple[str, bytes]]:
    """(relative path, bytes) of the runtime crate sources shipped as `atrgen.runtime`."""
    return _crate_sources(_package_root("atrgen.runtime", "solver_runtime"), "atrgen.runtime")


def server_files() -> list[tuple[str, bytes]]:
    """(relative path, bytes) of the server crate (`atrgen_server`), shipped as `atrgen.runtime`'s server/."""
    return _crate_sources(_package_root("atrgen.runtime", "solver_runtime") / "server", "atrgen.runtime/server")


def python_files() -> list[tuple[str, bytes]]:
    """(relative path, bytes) of the Python bindings crate (`atrgen_python`), shipped as `atrgen.runtime`'s python/."""
    return _crate_sources(_package_root("atrgen.runtime", "solver_runtime") / "python", "atrgen.runtime/python")


def runtime_manifest(text: str, name: str, build_metadata: str = "") -> str:
    """The runtime's Cargo.toml with the package renamed to `NAME_runtime` (library still `atrgen_runtime`)
    and, given `build_metadata`, its version tagged `X.Y.Z+build_metadata`.

    Two generated crates carry two copies of the runtime; with one package name cargo refuses to
    put both in one dependency graph ("package collision in the lockfile"). A per-solver package
    name lets several solvers link into one binary, while the code still says `atrgen_runtime`.
    The version tag keeps two different copies with the same package name apart in one target dir.
    """
    return _renamed_manifest(text, "atrgen_runtime", name, build_metadata)


def _renamed_manifest(text: str, lib: str, name: str, build_metadata: str) -> str:
    """A copied crate's Cargo.toml: package `lib` renamed to `NAME_<suffix>` (library still `lib`), the
    version tagged, the source workspace's `[workspace]` section dropped (the generated crate is the
    root), and a dependency on `atrgen_runtime = { path = ".." }` pointed at the copy in `../runtime`."""
    suffix = lib.removeprefix("atrgen_")
    pattern = re.compile(rf'^name\s*=\s*"{lib}"\s*$', re.MULTILINE)
    version = re.compile(r'^version\s*=\s*"([0-9A-Za-z.\-]+)"\s*$', re.MULTILINE)
    if not pattern.search(text) or not version.search(text) or re.search(r"^\[lib\]", text, re.MULTILINE):
        raise CodegenError(
            f'{lib} Cargo.toml: expected name = "{lib}", a version without build metadata and no [lib] section'
        )
    renamed = pattern.sub(f'name = "{name}_{suffix}"', text, count=1)
    if build_metadata:
        renamed = version.sub(lambda m: f'version = "{m.group(1)}+{build_metadata}"', renamed, count=1)
    # The [workspace] section (with the comment lines just above it) runs to the next section or the end.
    renamed = re.sub(r"(?:^#[^\n]*\n)*^\[workspace\]\n(?:^(?!\[)[^\n]*(?:\n|\Z))*", "", renamed, flags=re.MULTILINE)
    renamed = re.sub(
        r'^atrgen_runtime = \{ path = "\.\." \}$',
        f'atrgen_runtime = {{ path = "../runtime", package = "{name}_runtime" }}',
        renamed,
        flags=re.MULTILINE,
    )
    renamed = re.sub(
        r'^atrgen_server = \{ path = "\.\./server" \}$',
        f'atrgen_server = {{ path = "../server", package = "{name}_server" }}',
        renamed,
        flags=re.MULTILINE,
    )
    header = f"{generated_banner('#')}: copy of {lib} with the package renamed for {name}\n"
    return header + renamed.rstrip("\n") + f'\n\n[lib]\nname = "{lib}"\npath = "src/lib.rs"\n'


def runtime_copy(rel: str, data: bytes, name: str, build_metadata: str = "", lib: str = "atrgen_runtime") -> bytes:
    """One source of the runtime (or, with `lib="atrgen_server"`, the server crate) as it goes into the
    crate: with the generated-file banner (and, for Cargo.toml, the package renamed and the version
    tagged), so no file of the crate looks like one to edit by hand."""
    text = data.decode("utf-8")
    if rel == "Cargo.toml":
        return _renamed_manifest(text, lib, name, build_metadata).encode("utf-8")
    note = f"copy of {lib}'s {rel}"
    if rel.endswith(".rs"):
        return f"{generated_banner('//')}: {note}\n{text}".encode()
    if rel.endswith(".md"):
        return f"<!-- {generated_banner('').strip()}: {note} -->\n{text}".encode()
    raise CodegenError(f"{lib} file {rel}: no comment syntax known for its generated-file banner")


def server_copy(rel: str, data: bytes, name: str, build_metadata: str = "") -> bytes:
    """One source of the server crate as it goes into the crate (see `runtime_copy`)."""
    return runtime_copy(rel, data, name, build_metadata, lib="atrgen_server")


def _tagged_copies(folder: str, sources: list[tuple[str, bytes]], name: str, lib: str) -> dict[str, bytes]:
    """The copies of one crate below `folder`/, its version tagged with a hash of its own untagged copies."""
    bare = {f"{folder}/{rel}": runtime_copy(rel, data, name, lib=lib) for rel, data in sources}
    meta = _files_hash(bare)[:IDENTITY_HEX]
    return {f"{folder}/{rel}": runtime_copy(rel, data, name, meta, lib=lib) for rel, data in sources}


def _jinja_env(sources: dict[str, str]) -> jinja2.Environment:
    return jinja2.Environment(
        loader=jinja2.DictLoader(sources),
        autoescape=False,
        undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
    )


@dataclass(frozen=True)
class RenderedCrate:
    """The files of one crate (relative path -> bytes) and the hash of everything they came from."""

    name: str
    files: dict[str, bytes]
    input_hash: str
    manifest: dict[str, Any]


def _context(
    problem: Problem,
    gen: GeneratedC,
    solver: SolverSettings,
    build: BuildSettings,
    bins: list[str],
    description: str,
    notes: str,
) -> dict[str, Any]:
    alm = None
    if problem.f1 is not None:
        assert problem.c_set is not None and problem.y_set is not None  # set together by with_aug_lagrangian
        alm = {"c_set": problem.c_set.render_rust(), "y_set": problem.y_set.render_rust()}
    return {
        "name": build.name,
        "version": __version__,
        "description": description,
        "notes": notes,
        "banner": generated_banner,
        "n_u": problem.n_u,
        "n_p": problem.n_p,
        "n_f1": problem.n_f1,
        "n_f2": problem.n_f2,
        "u_set": problem.u_set.render_rust(),
        "u_set_name": type(problem.u_set).__name__,
        "alm": alm,
        "settings": solver.rust_fields(),
        "solver_settings": solver.to_dict(),
        "c_filename": gen.c_filename,
        "h_filename": gen.h_filename,
        "cost_grad_work": gen.cost_grad_work,
        "constraints_work": gen.constraints_work,
        "cost_constraints_work": gen.cost_constraints_work,
        "psi_grad_work": gen.psi_grad_work,
        "alm_psi_grad_work": gen.alm_psi_grad_work,
        "stage_model_work": gen.stage_model_work,
        "stages": problem.stages if gen.stage_model_work else None,
        "bins": bins,
    }


def _render_templates(templates: list[tuple[str, str]], ctx: dict[str, Any]) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    env = _jinja_env(dict(templates))
    for rel, _ in templates:
        try:
            text = env.get_template(rel).render(**ctx)
        except jinja2.TemplateError as err:
            raise CodegenError(f"template {rel}: {err}") from None
        files[rel[: -len(".jinja")]] = text.encode("utf-8")
    return files


def _files_hash(files: dict[str, bytes], settings_json: str | None = None) -> str:
    """sha256 (hex) over the settings (if given) and every (path, bytes) of `files`, in path order."""
    h = hashlib.sha256()
    if settings_json is not None:
        h.update(b"settings\0" + hashlib.sha256(settings_json.encode()).digest())
    for rel, data in sorted(files.items()):
        h.update(rel.encode() + b"\0" + hashlib.sha256(data).digest())
    return h.hexdigest()


def render_crate(
    problem: Problem,
    build: BuildSettings,
    solver: SolverSettings | None = None,
    description: str = "",
    extra_manifest: dict[str, Any] | None = None,
    notes: str = "",
) -> RenderedCrate:
    """Produce every file of the crate for `problem`, named `build.name`, in memory."""
    if not isinstance(problem, Problem):
        raise ConfigError(f"problem: got {type(problem).__name__}, expected an atrgen Problem")
    solver = solver or SolverSettings()
    if solver.gauss_newton and (why := gauss_newton_unavailable(problem)) is not None:
        raise ConfigError(f"SolverSettings.gauss_newton: got true, expected false for this problem: {why}")
    gen = generate_c(problem, build.name, stage_model=solver.gauss_newton)
    templates = template_files()
    runtime = runtime_files()
    bins = sorted(rel[len("src/bin/") : -len(".rs.jinja")] for rel, _ in templates if rel.startswith("src/bin/"))
    ctx = _context(problem, gen, solver, build, bins, description or f"atrgen solver {build.name}", notes)

    # cargo names the build outputs of a path package after its name, version and path relative to its
    # own workspace root -- the same for two crates NAME in two directories -- and may then call the
    # second one fresh and hand over the first one's binary in a shared target dir. So each package's
    # version carries (as semver build metadata) a hash of its own files as rendered with the bare version.
    runtime_tagged = {
        **_tagged_copies("runtime", runtime, build.name, "atrgen_runtime"),
        **_tagged_copies("server", server_files(), build.name, "atrgen_server"),
        **_tagged_copies("python", python_files(), build.name, "atrgen_python"),
    }

    settings_json = json.dumps(
        {
            "solver": solver.to_dict(),
            "name": build.name,
            "debug": build.debug,
            "target": build.target,
            "vendor": build.vendor,
            "static": build.static,
            "extra": extra_manifest or {},
        },
        sort_keys=True,
    )
    generated_c = {
        f"c/{gen.c_filename}": gen.c_source.encode("utf-8"),
        f"c/{gen.h_filename}": gen.header.encode("utf-8"),
        # cross targets' linkers (and vendor/ with --vendor), for cargo run in the crate by hand too
        ".cargo/config.toml": cargo_config(generated_banner("#"), build.vendor).encode("utf-8"),
    }
    bare = {**_render_templates(templates, {**ctx, "crate_version": CRATE_VERSION}), **generated_c, **runtime_tagged}
    crate_version = f"{CRATE_VERSION}+{_files_hash(bare, settings_json)[:IDENTITY_HEX]}"
    files = {**_render_templates(templates, {**ctx, "crate_version": crate_version}), **generated_c, **runtime_tagged}

    # The hash covers everything the crate is made of: the C code, the settings, the rendered templates
    # and the runtime sources -- i.e. every generated file, so any change to the generator shows too.
    input_hash = _files_hash(files, settings_json)

    manifest = {
        "_generated": generated_banner("").strip(),
        "atrgen_version": __version__,
        "name": build.name,
        "input_hash": input_hash,
        # The package version, whose build metadata hashes the crate's sources; a Python extension built
        # by `atrgen build --python` reports it, so `atrgen.load_solver` can tell a stale one.
        "crate_version": crate_version,
        "dimensions": {"n_u": problem.n_u, "n_p": problem.n_p, "n_f1": problem.n_f1, "n_f2": problem.n_f2},
        "solver_settings": solver.to_dict(),
        "build": {"debug": build.debug, "target": build.target, "vendor": build.vendor, "static": build.static},
        "constraints": {
            "U": type(problem.u_set).__name__,
            "C": None if problem.c_set is None else type(problem.c_set).__name__,
        },
        "problem": extra_manifest or {},
        "files": {rel: hashlib.sha256(data).hexdigest() for rel, data in sorted(files.items())},
    }
    files[MANIFEST] = (json.dumps(manifest, indent=2, sort_keys=False, ensure_ascii=False) + "\n").encode("utf-8")
    return RenderedCrate(build.name, dict(sorted(files.items())), input_hash, manifest)


def read_manifest(crate_dir: Path) -> dict[str, Any] | None:
    """The manifest of an existing crate, or None when there is none (or it is unreadable)."""
    path = Path(crate_dir) / MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def write_crate(rendered: RenderedCrate, crate_dir: Path) -> list[str]:
    """Write the files below `crate_dir`, touching only those whose bytes changed; returns their paths.

    Files atrgen generated earlier but no longer produces are removed (per the old manifest), so a
    stale source never lingers; other files (Cargo.lock, vendor/, target/) are left alone.
    """
    crate_dir = Path(crate_dir)
    old = read_manifest(crate_dir) or {}
    changed = []
    for rel, data in rendered.files.items():
        path = crate_dir / rel
        if path.is_file() and path.read_bytes() == data:
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        changed.append(rel)
    for rel in sorted(set(old.get("files", {})) - set(rendered.files)):
        if rel.startswith("/") or ".." in Path(rel).parts:
            continue  # a manifest edited by hand must not make us delete outside the crate
        stale = crate_dir / rel
        if stale.is_file():
            stale.unlink()
    return changed
