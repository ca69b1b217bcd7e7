"""`atrgen bench`: replay one recorded workload through atrgen and its peers, side by side.

Runs (each a sequence of solves of the same problems, in the closed loop's order):

* atrgen in-process, warm and cold: the generated crate's `NAME-bench` binary;
* atrgen from Python, in-process: the crate's Python extension (`atrgen build --python`,
  `atrgen.load_solver`), one `Solver` object (warm-started per object as the server per connection);
* atrgen over TCP from Python: a persistent line-mode connection (`atrgen.client.SolverClient`, the server
  warm-starts within the connection) and the one-shot form (`solve_one_shot`, a new connection per solve,
  the previous solution sent as `initial_guess`);
* CasADi `ipopt`, `sqpmethod` (qrqp) and `alpaqa` through `nlpsol`, warm (previous solution) and cold;
* Optimization Engine: in-process (a Rust program linking its generated crate), warm and cold, and its TCP
  server in the one-shot form (the only one it speaks), when `opengen` is installed.

The in-process programs run IN_PROCESS_REPEATS times each, interleaved, and every solve's time is its
median over the passes (the machine is shared; see `replay_interleaved`). The accuracy reference is IPOPT
warm-started on the same instance (hard distance band); every solution is judged by the same CasADi
function: its cost and its predicted distances d_1..d_N.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from atrgen.bench import casadi_peers, opengen_peer, stats
from atrgen.bench.cargo_env import cargo_target_dir
from atrgen.bench.formulation import BenchProblem, bench_problem
from atrgen.bench.records import Results, read_results, write_workload
from atrgen.bench.workload import load_or_record, subset
from atrgen.build import default_cargo_target_dir
from atrgen.errors import AtrgenError, BuildError, ConfigError

Log = Callable[[str], None]

#: `--quick` replays every QUICK_EVERY-th problem of the workload.
QUICK_EVERY = 10
#: A solve is "within tolerance" of IPOPT when its cost is within this relative gap (or cheaper) ...
COST_TOLERANCE = 1e-3
#: ... and every predicted |d - l| <= delta + this [m]. The penalty method stops at ||F2|| <= 1e-4 (in m^2),
#: i.e. d up to ~1e-4 m beyond the band: that is the solver's stated constraint tolerance.
DISTANCE_TOLERANCE = 1e-4
CRATE_NAME = "atr_formation"
#: The default inner tolerance (1e-4) leaves cost gaps of up to a few 1e-2 on the smallest costs; this one
#: brings every atrgen solve within COST_TOLERANCE, and both atrgen and OpEn are also timed with it.
TIGHT_TOLERANCE = 1e-5
#: In-process replays are cheap (a few ms per pass): each runs this many times, interleaved.
IN_PROCESS_REPEATS = 5


@dataclass
class Run:
    """One replay of the workload by one solver through one channel."""

    name: str
    solver: str
    channel: str  # in-process | tcp-persistent | tcp-one-shot | casadi-nlpsol
    start: str  # warm | cold
    results: Results | None  # None until replayed
    baseline: str  # the atrgen run this one is compared with
    note: str = ""


# -- atrgen -------------------------------------------------------------------------------------------


def _target_dir() -> Path:
    return default_cargo_target_dir().resolve()


def bench_target_dir() -> Path:
    """The benchmark's own cargo target dir, `$CARGO_TARGET_DIR/atrgen-bench`.

    cargo gives two crates with the same name and version the same artifact and fingerprint names in
    one target dir whatever their directory, so a second `atr_formation` (a test's, with another N)
    makes the first's build "fresh" and hands it the other's binary. Nobody else builds here.
    """
    return _target_dir() / "atrgen-bench"


def build_atrgen(
    crate_dir: Path,
    log: Log,
    target_dir: Path | None = None,
    python: bool = True,
    config: Any = None,
    name: str = CRATE_NAME,
) -> dict[str, Any]:
    """`atrgen build` of the two-ATR crate into `crate_dir` (hash-skipped when unchanged) + its bench binary,
    with `python` also its Python extension (`atrgen build --python`).

    Built in `target_dir` (default `bench_target_dir()`) from `config` (a `FormationConfig`, default the
    built-in one); `name` is the crate's (another name for another config keeps their artifacts apart).
    """
    from atrgen.build import build_spec
    from atrgen.formation import FormationConfig
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    cfg = config or FormationConfig()
    with cargo_target_dir(target_dir or bench_target_dir()):
        t0 = time.perf_counter()
        result = build_spec(
            formation_spec(cfg),
            BuildSettings(name=name, out_dir=crate_dir),
            echo=lambda line: None,
            python=python,
        )
        build_s = time.perf_counter() - t0
        bench_bin = _bench_binary(crate_dir, name)
    return {
        "server_binary": result.binary,
        "bench_binary": bench_bin,
        "build_s": build_s,
        "skipped": result.skipped,
        "crate_dir": Path(crate_dir),
    }


def _bench_binary(crate_dir: Path, name: str = CRATE_NAME) -> Path:
    """Path of `NAME-bench` (cargo already built it with `--bins`; this call is a no-op build)."""
    cmd = [
        "cargo",
        "build",
        "--release",
        "--quiet",
        "--manifest-path",
        str(Path(crate_dir).resolve() / "Cargo.toml"),
        "--bin",
        f"{name}-bench",
        "--message-format=json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"cargo could not build {name}-bench", cmd, proc.stderr[-3000:])
    for line in proc.stdout.splitlines():
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if msg.get("reason") == "compiler-artifact" and msg.get("executable"):
            return Path(msg["executable"])
    raise BuildError(f"cargo built no {name}-bench executable", cmd, proc.stderr[-3000:])


def replay_binary(
    binary: Path, workload: Path, mode: str, work_dir: Path, extra: tuple[str, ...] = ()
) -> tuple[Results, dict[str, Any]]:
    """Run a Rust bench program (atrgen's or OpEn's) over the workload file; returns its records and summary."""
    out = work_dir / f"{binary.name}-{mode}{'-'.join(('',) + extra)}.res"
    args = [str(binary), str(workload), str(out), "--mode", mode, *extra]
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        raise BuildError(f"{binary.name} failed (exit code {proc.returncode})", args, proc.stderr[-3000:])
    summary: dict[str, Any] = {}
    for line in proc.stdout.splitlines():
        if line.startswith("{"):
            summary = json.loads(line)
    return read_results(out), summary


def replay_interleaved(
    jobs: list[tuple[Run, Path, str, tuple[str, ...]]],
    workload: Path,
    work_dir: Path,
    repeats: int | None = None,
) -> dict[str, dict[str, Any]]:
    """Replay every in-process job `repeats` times, round-robin, and keep each solve's median time.

    On a shared machine a preemption lands on one pass, not on all: the per-solve median over passes run
    side by side removes it, and no solver gets the quieter minute. The solutions and iteration counts
    are the same in every pass (the programs are deterministic); the first pass's are kept. Fills
    `run.results` of every job and returns each program's JSON summary.
    """
    repeats = IN_PROCESS_REPEATS if repeats is None else repeats
    if repeats < 1:
        raise ConfigError(f"repeats: got {repeats!r}, expected an integer >= 1")
    passes: dict[str, list[Results]] = {run.name: [] for run, *_ in jobs}
    summaries: dict[str, dict[str, Any]] = {}
    for _ in range(repeats):
        for run, binary, mode, args in jobs:
            res, summary = replay_binary(binary, workload, mode, work_dir, args)
            passes[run.name].append(res)
            summaries.setdefault(run.name, summary)
    for run, *_ in jobs:
        first = passes[run.name][0]
        wall = np.median(np.array([r.wall_s for r in passes[run.name]]), axis=0)
        own = np.median(np.array([r.solver_s for r in passes[run.name]]), axis=0)
        run.results = Results(
            wall, own, first.exit_status, first.outer_iterations, first.inner_iterations, first.cost, first.solutions
        )
    return summaries


def _results_from_replies(replies: list[Any], wall: list[float], n_u: int) -> Results:
    n = len(replies)
    sols = np.zeros((n, n_u))
    status, outer, inner, cost, own = [], np.zeros(n, int), np.zeros(n, int), np.zeros(n), np.zeros(n)
    for k, r in enumerate(replies):
        sols[k] = r.solution
        status.append(r.exit_status)
        outer[k] = r.num_outer_iterations
        inner[k] = r.num_inner_iterations
        cost[k] = r.cost
        own[k] = r.solve_time_ms / 1e3
    return Results(np.array(wall), own, status, outer, inner, cost, sols)


def vm_status(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM (peak) of a process, in bytes, from /proc/PID/status."""
    out: dict[str, int] = {}
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return out
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024
    return out


def replay_tcp_persistent(server_binary: Path, params: np.ndarray, n_u: int) -> tuple[Results, dict[str, int]]:
    """One persistent connection; the server warm-starts each Run from the previous one."""
    from atrgen.client import SolverServer

    replies, wall = [], []
    with SolverServer(server_binary) as server:
        with server.client(timeout=10.0) as client:
            for p in params:
                t0 = time.perf_counter()
                replies.append(client.solve(p))
                wall.append(time.perf_counter() - t0)
            memory = vm_status(server.process.pid) if server.process is not None else {}
    return _results_from_replies(replies, wall, n_u), memory


def replay_python_in_process(crate_dir: Path, params: np.ndarray, n_u: int) -> Results:
    """One `Solver` of the crate's Python extension, called as the closed loop calls the TCP client."""
    from atrgen.inprocess import load_solver

    solver = load_solver(crate_dir)
    replies, wall = [], []
    for p in params:
        t0 = time.perf_counter()
        replies.append(solver.solve(p))
        wall.append(time.perf_counter() - t0)
    return _results_from_replies(replies, wall, n_u)


def replay_open_python(module: Path, params: np.ndarray, n_u: int) -> Results:
    """OpEn's own Python bindings: stateless, so the previous solution goes in as `initial_guess`."""
    solver = opengen_peer.load_python(module)
    replies, wall = [], []
    guess = None
    for p in params:
        t0 = time.perf_counter()
        response = solver.run(p, guess, None, None)
        status = response.get()
        wall.append(time.perf_counter() - t0)
        if not response.is_ok():
            raise BuildError(f"OpEn's Python bindings failed: [{status.code}] {status.message}")
        replies.append(status)
        guess = status.solution
    return _results_from_replies(replies, wall, n_u)


def replay_tcp_one_shot(port: int, params: np.ndarray, n_u: int) -> Results:
    """A new connection per solve (OpEn's form), the previous solution sent as `initial_guess`."""
    return replay_tcp_one_shot_interleaved([port], params, n_u)[0]


def replay_tcp_one_shot_interleaved(ports: list[int], params: np.ndarray, n_u: int) -> list[Results]:
    """`replay_tcp_one_shot` against several servers at once, request by request in turn, so that the
    machine's load drifts the same way for all of them (one Results per port, in order)."""
    from atrgen.client import solve_one_shot

    replies: list[list[Any]] = [[] for _ in ports]
    wall: list[list[float]] = [[] for _ in ports]
    guesses: list[Any] = [None for _ in ports]
    for p in params:
        for i, port in enumerate(ports):
            t0 = time.perf_counter()
            r = solve_one_shot("127.0.0.1", port, p, initial_guess=guesses[i], timeout=10.0)
            wall[i].append(time.perf_counter() - t0)
            replies[i].append(r)
            guesses[i] = r.solution
    return [_results_from_replies(replies[i], wall[i], n_u) for i in range(len(ports))]


def measure_build_times(work: Path, cold: bool, log: Log) -> dict[str, Any]:
    """`atrgen build` into a fresh crate dir: with the benchmark's (warm) target dir, and (cold) an empty one."""
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="atrgen-bench-build-", dir=work) as tmp:
        tmp_path = Path(tmp)
        log("timing `atrgen build` with a warm cargo cache ...")
        warm = build_atrgen(tmp_path / "warm" / CRATE_NAME, log, python=False)
        out["warm_s"] = warm["build_s"]
        if cold:
            log("timing `atrgen build` with an empty CARGO_TARGET_DIR (cold; compiles every dependency) ...")
            res = build_atrgen(tmp_path / "cold" / CRATE_NAME, log, target_dir=tmp_path / "cold-target", python=False)
            out["cold_s"] = res["build_s"]
    return out


# -- the whole benchmark ------------------------------------------------------------------------------


def _evaluate(problem: BenchProblem, params: np.ndarray, solutions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fn = problem.metrics_function().map(params.shape[0])
    cost, dist = fn(solutions.T, params.T)
    return np.asarray(cost).reshape(-1), np.asarray(dist).T


def summarize(runs: list[Run], problem: BenchProblem, params: np.ndarray, reference: Results) -> dict[str, Any]:
    """Per run: time and iteration statistics, exit statuses, accuracy against `reference`, ratio to its baseline."""
    ref_cost, _ = _evaluate(problem, params, reference.solutions)
    out: dict[str, Any] = {}
    for run in runs:
        res = run.results
        if res is None:
            raise AtrgenError(f"benchmark run {run.name!r} has no results: it was never replayed")
        cost, dist = _evaluate(problem, params, res.solutions)
        statuses: dict[str, int] = {}
        for s in res.exit_status:
            statuses[s] = statuses.get(s, 0) + 1
        out[run.name] = {
            "solver": run.solver,
            "channel": run.channel,
            "start": run.start,
            "baseline": run.baseline,
            "note": run.note,
            "wall": stats.time_summary(res.wall_s),
            "solver_time": stats.time_summary(np.maximum(res.solver_s, 0.0)),
            "iterations": stats.iteration_summary(res.inner_iterations),
            "outer_iterations": stats.iteration_summary(res.outer_iterations),
            "exit_status": statuses,
            "accuracy": stats.accuracy_summary(
                cost, ref_cost, dist, problem.length, problem.delta, COST_TOLERANCE, DISTANCE_TOLERANCE
            ),
        }
    for s in out.values():
        base = out.get(s["baseline"])
        s["ratio_to_baseline_median"] = stats.ratio(s["wall"]["median_us"], base["wall"]["median_us"]) if base else None
        s["ratio_to_baseline_p99"] = stats.ratio(s["wall"]["p99_us"], base["wall"]["p99_us"]) if base else None
    return out


#: Column headers of the results table (Markdown escapes the pipes in `|rel. cost gap|` itself).
TABLE_COLUMNS = (
    "run",
    "median µs",
    "p90 µs",
    "p99 µs",
    "max µs",
    "× atrgen (median)",
    "iterations (median / max)",
    "|rel. cost gap| p99 / max",
    "max dist. violation [mm] (< 0: inside the band by)",
    "within tol.",
    "not converged",
)


def _table_rows(summary: dict[str, Any], skipped: dict[str, str]) -> list[list[str]]:
    """One row of cells per run (times in µs, ratio = run median / its atrgen baseline's median)."""
    rows = []
    for name, s in summary.items():
        w, a, it = s["wall"], s["accuracy"], s["iterations"]
        ratio = s["ratio_to_baseline_median"]
        ratio_txt = "—" if name == s["baseline"] else f"{ratio:.1f} (vs {s['baseline']})"
        not_conv = sum(v for k, v in s["exit_status"].items() if k != "Converged")
        rows.append(
            [
                name,
                f"{w['median_us']:.1f}",
                f"{w['p90_us']:.1f}",
                f"{w['p99_us']:.1f}",
                f"{w['max_us']:.1f}",
                ratio_txt,
                f"{it['median']:.0f} / {it['max']:.0f}",
                f"{a['p99_abs_rel_cost_gap']:.1e} / {a['max_abs_rel_cost_gap']:.1e}",
                f"{1e3 * a['max_distance_violation_m']:+.4f}",
                f"{a['solves_within_tolerance']}/{a['solves']}",
                str(not_conv),
            ]
        )
    for name, why in skipped.items():
        rows.append([name, f"skipped: {why}"] + [""] * (len(TABLE_COLUMNS) - 2))
    return rows


def format_table(summary: dict[str, Any], skipped: dict[str, str]) -> str:
    """The Markdown table of the runs (bench.md, docs/BENCHMARKS.md)."""
    head = "| " + " | ".join(c.replace("|", "\\|") for c in TABLE_COLUMNS) + " |\n"
    head += "|---|" + "---:|" * (len(TABLE_COLUMNS) - 1) + "\n"
    rows = ["| " + " | ".join(row) + " |" for row in _table_rows(summary, skipped)]
    return head + "\n".join(rows) + "\n"


def format_text_table(summary: dict[str, Any], skipped: dict[str, str]) -> str:
    """The same table for a terminal: columns aligned, numbers right-aligned, no Markdown."""
    rows = _table_rows(summary, skipped)
    cells = [list(TABLE_COLUMNS)] + rows
    widths = [
        max(len(row[i]) for row in cells if not row[1].startswith("skipped") or i == 0)
        for i in range(len(TABLE_COLUMNS))
    ]

    def line(row: list[str]) -> str:
        if row[1].startswith("skipped"):
            return f"{row[0]:<{widths[0]}}  {row[1]}"
        return "  ".join(c.ljust(widths[0]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)).rstrip()

    return "\n".join([line(cells[0]), "  ".join("-" * w for w in widths)] + [line(r) for r in rows]) + "\n"


def plot(summary_runs: list[Run], path: Path) -> None:
    """Box plot of the per-solve wall times of every run (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 0.45 * len(summary_runs) + 1.5))
    data = [np.maximum(r.results.wall_s * 1e6, 1e-3) for r in summary_runs if r.results is not None]
    # `orientation` replaced `vert` in Matplotlib 3.10.
    major, minor = (int(x) for x in matplotlib.__version__.split(".")[:2])
    horizontal = {"orientation": "horizontal"} if (major, minor) >= (3, 10) else {"vert": False}
    ax.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2}, **horizontal)
    ax.set_yticks(range(1, len(summary_runs) + 1), [r.name for r in summary_runs])
    ax.set_xscale("log")
    ax.set_xlabel("wall time per solve [µs] (box: quartiles, whiskers: p1-p99)")
    ax.invert_yaxis()
    ax.grid(True, axis="x", which="both", alpha=0.3)
    ax.set_title("Two-ATR NMPC, recorded case-2 closed loop with noise")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def machine() -> dict[str, Any]:
    """nproc, the CPU model and the versions that produced the figures."""
    import casadi

    info: dict[str, Any] = {
        "nproc": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
    }
    try:
        info["lscpu"] = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()[:10]
    except OSError:
        info["lscpu"] = []
    for line in info["lscpu"]:
        if line.startswith("Model name:"):
            info["cpu"] = line.split(":", 1)[1].strip()
    info["casadi"] = casadi.__version__
    try:
        info["rustc"] = subprocess.run(["rustc", "--version"], capture_output=True, text=True).stdout.strip()
    except OSError:
        info["rustc"] = None
    if opengen_peer.available():
        from importlib.metadata import version

        info["opengen"] = version("opengen")
    return info


def run_bench(
    out_dir: Path,
    quick: bool = False,
    crate_dir: Path = Path("generated") / "bench" / CRATE_NAME,
    open_dir: Path = Path("generated") / "bench_open",
    limit: int | None = None,
    include_open: bool = True,
    measure_builds: bool = True,
    params: np.ndarray | None = None,
    workload_meta: dict[str, Any] | None = None,
    log: Log = print,
    table_out: Log | None = None,
) -> dict[str, Any]:
    """Run every solver over the workload; writes DIR/bench.json, DIR/bench.md and DIR/bench_times.png.

    `log` gets the progress lines; `table_out` the results table for a terminal (default: `log`).

    The workload is the recorded case-2 closed loop (recorded into `out_dir` on first use) unless
    `params` (n_problems, 112) is given; `quick` keeps every 10th problem, `limit` the first `limit`.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / "work"
    work.mkdir(exist_ok=True)

    if params is None:
        params_all, wl_meta = load_or_record(out_dir, log=log)
    else:
        params_all = np.asarray(params, dtype=float)
        wl_meta = workload_meta or {"source": "given by the caller", "steps": int(params_all.shape[0])}
    params = subset(params_all, QUICK_EVERY) if quick else params_all
    if limit is not None:
        if limit < 1:
            raise ConfigError(f"limit: got {limit!r}, expected an integer >= 1")
        params = params[:limit]
    wl_path = work / "replayed.f64"
    write_workload(wl_path, params)
    n = params.shape[0]
    log(f"workload: {n} problems ({f'every {QUICK_EVERY}th of ' if quick else ''}{params_all.shape[0]} recorded)")

    problem = bench_problem()
    if params.ndim != 2 or params.shape[1] != problem.n_p:
        raise ConfigError(f"workload: got shape {params.shape}, expected (n_problems, {problem.n_p}) parameters")
    runs: list[Run] = []
    skipped: dict[str, str] = {}
    extra: dict[str, Any] = {}

    log(f"building the atrgen solver in {crate_dir} (`atrgen build`, skipped when up to date) ...")
    built = build_atrgen(Path(crate_dir), log)
    extra["atrgen_build"] = {"build_s": built["build_s"], "skipped": built["skipped"]}
    tight = f"tol {TIGHT_TOLERANCE:g}"
    tight_args = ("--tolerance", repr(TIGHT_TOLERANCE))
    # (run, binary, mode, extra args); replayed together, round-robin, see `replay_interleaved`.
    in_process: list[tuple[Run, Path, str, tuple[str, ...]]] = []
    for mode in ("warm", "cold"):
        run = Run(f"atrgen in-process {mode}", "atrgen", "in-process", mode, None, f"atrgen in-process {mode}")
        in_process.append((run, built["bench_binary"], mode, ()))
    run = Run(
        f"atrgen in-process warm {tight}",
        "atrgen",
        "in-process",
        "warm",
        None,
        f"atrgen in-process warm {tight}",
        f"inner tolerance {TIGHT_TOLERANCE:g} instead of 1e-4",
    )
    in_process.append((run, built["bench_binary"], "warm", tight_args))

    ob = None
    if not include_open:
        skipped["OpEn"] = "disabled (--no-open)"
    elif not opengen_peer.available():
        skipped["OpEn"] = "opengen not installed (pip install 'atrgen[bench]')"
    else:
        log(f"building the Optimization Engine solver in {open_dir} (opengen; skipped when up to date) ...")
        from atrgen.settings import SolverSettings

        # Optimization Engine's own defaults (REFERENCE §6) on the thesis's penalty form
        settings = SolverSettings().to_dict()
        ob = opengen_peer.build(problem, settings, Path(open_dir), log=log)
        settings_tight = {
            **settings,
            "tolerance": TIGHT_TOLERANCE,
            "initial_tolerance": max(TIGHT_TOLERANCE, settings["initial_tolerance"]),
        }
        ob_tight = opengen_peer.build(
            problem, settings_tight, Path(open_dir), name=opengen_peer.OPEN_NAME + "_tight", log=log
        )
        extra["open_build"] = {"build_s": ob["build_s"] + ob_tight["build_s"], "cached": ob["cached"]}
        for mode in ("warm", "cold"):
            run = Run(
                f"OpEn in-process {mode}",
                "OpEn",
                "in-process",
                mode,
                None,
                f"atrgen in-process {mode}",
                "warm: previous solution only (OpEn's server policy)",
            )
            in_process.append((run, ob["bench_binary"], mode, ()))
        run = Run(
            f"OpEn in-process warm {tight}",
            "OpEn",
            "in-process",
            "warm",
            None,
            f"atrgen in-process warm {tight}",
            f"generated with tolerance {TIGHT_TOLERANCE:g}",
        )
        in_process.append((run, ob_tight["bench_binary"], "warm", ()))

    log(f"in-process replays ({IN_PROCESS_REPEATS} interleaved passes each) ...")
    summaries = replay_interleaved(in_process, wl_path, work)
    runs.extend(run for run, *_ in in_process)
    first = summaries.get(in_process[0][0].name, {})
    extra["cache_size_bytes"] = first.get("cache_size_bytes")
    extra["cache_size_floats"] = first.get("cache_size_floats")

    log("atrgen from Python, in-process ...")
    res = replay_python_in_process(built["crate_dir"], params, problem.n_u)
    runs.append(
        Run(
            "atrgen from Python, in-process",
            "atrgen",
            "python-in-process",
            "warm",
            res,
            "atrgen in-process warm",
            "the Python extension (atrgen build --python), one Solver object",
        )
    )

    log("atrgen over TCP ...")
    res, memory = replay_tcp_persistent(built["server_binary"], params, problem.n_u)
    runs.append(
        Run(
            "atrgen TCP persistent",
            "atrgen",
            "tcp-persistent",
            "warm",
            res,
            "atrgen TCP persistent",
            "Python client, line mode; server-side warm start",
        )
    )
    extra["server_memory_bytes"] = memory
    from atrgen.client import SolverServer

    # The two one-shot rows are measured interleaved, request by request, so they share the load.
    with SolverServer(built["server_binary"]) as server:
        if ob is not None:
            with opengen_peer.tcp_server(ob["tcp_binary"]) as (port, pid):
                res, open_res = replay_tcp_one_shot_interleaved([server.port, port], params, problem.n_u)
                extra["open_server_memory_bytes"] = vm_status(pid)
        else:
            res, open_res = replay_tcp_one_shot(server.port, params, problem.n_u), None
    runs.append(
        Run(
            "atrgen TCP one-shot",
            "atrgen",
            "tcp-one-shot",
            "warm",
            res,
            "atrgen TCP one-shot",
            "new connection per solve, previous solution as initial_guess; interleaved with OpEn's",
        )
    )
    if open_res is not None:
        runs.append(
            Run(
                "OpEn TCP one-shot",
                "OpEn",
                "tcp-one-shot",
                "warm",
                open_res,
                "atrgen TCP one-shot",
                "its only form; previous solution as initial_guess; interleaved with atrgen's",
            )
        )
    if ob is not None:
        log("OpEn from Python, in-process (its own Python bindings) ...")
        try:
            obp = opengen_peer.build_python(problem, settings, Path(open_dir), log=log)
        except BuildError as exc:
            skipped["OpEn from Python, in-process"] = f"its Python bindings did not build: {str(exc)[:160]}"
        else:
            extra["open_python_build"] = {"build_s": obp["build_s"], "cached": obp["cached"]}
            res = replay_open_python(obp["module"], params, problem.n_u)
            runs.append(
                Run(
                    "OpEn from Python, in-process",
                    "OpEn",
                    "python-in-process",
                    "warm",
                    res,
                    "atrgen from Python, in-process",
                    "opengen's with_build_python_bindings() (PyO3 0.12); previous solution as initial_guess",
                )
            )

    for peer in casadi_peers.PEERS:
        for mode in ("warm", "cold"):
            log(f"CasADi {peer.name} {mode} ...")
            res = casadi_peers.replay(problem, peer, params, warm=(mode == "warm"))
            runs.append(
                Run(f"casadi {peer.name} {mode}", peer.name, "casadi-nlpsol", mode, res, f"atrgen in-process {mode}")
            )

    if measure_builds:
        extra["build_times"] = measure_build_times(work, cold=not quick, log=log)

    reference = next(r.results for r in runs if r.name == "casadi ipopt warm")
    if reference is None:
        raise AtrgenError("benchmark: the IPOPT reference run was never replayed")
    summary = summarize(runs, problem, params, reference)
    table = format_table(summary, skipped)
    plot(runs, out_dir / "bench_times.png")
    doc = {
        "command": "atrgen bench" + (" --quick" if quick else "") + f" --out {out_dir}",
        "quick": quick,
        "problems": n,
        "workload": wl_meta,
        "problem_source": problem.source,
        "reference": "casadi ipopt warm (hard distance band, same instance)",
        "cost_tolerance": COST_TOLERANCE,
        "distance_tolerance_m": DISTANCE_TOLERANCE,
        "machine": machine(),
        "runs": summary,
        "skipped": skipped,
        **extra,
        "total_s": time.perf_counter() - t_start,
    }
    (out_dir / "bench.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out_dir / "bench.md").write_text(table)
    (table_out or log)(format_text_table(summary, skipped))
    log(_extras_text(doc))
    shutil.rmtree(work, ignore_errors=True)
    return doc


def _extras_text(doc: dict[str, Any]) -> str:
    lines = []
    if doc.get("cache_size_bytes") is not None:
        lines.append(f"solver cache: {doc['cache_size_bytes']} bytes ({doc['cache_size_floats']} f64)")
    for who, key in (("atrgen", "server_memory_bytes"), ("OpEn", "open_server_memory_bytes")):
        mem = doc.get(key) or {}
        if mem:
            mib = {k: v / 2**20 for k, v in mem.items()}
            rss, peak = mib.get("VmRSS", 0.0), mib.get("VmHWM", 0.0)
            lines.append(f"{who} server memory: VmRSS {rss:.1f} MiB, peak {peak:.1f} MiB")
    bt = doc.get("build_times") or {}
    if "warm_s" in bt:
        lines.append(f"atrgen build, warm cargo cache: {bt['warm_s']:.1f} s")
    if "cold_s" in bt:
        lines.append(f"atrgen build, empty CARGO_TARGET_DIR: {bt['cold_s']:.1f} s")
    lines.append(f"bench.json, bench.md and bench_times.png written; total {doc['total_s']:.0f} s")
    return "\n".join(lines)
