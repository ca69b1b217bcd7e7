"""Closed-loop runs in parallel: in worker processes on this machine, or on a Dask distributed cluster.

A run is described completely by a `RunSpec` (a frozen dataclass passed to the worker by value): the case or
trajectory file, the seed, the controller, the formation config, the noise, any further keyword of
`atrgen.sim.runner.simulate` (`sim_options`: new simulation options pass through here without changes to this
module), and where a TCP run finds its solver (`SolverSource`).

Each worker process (or thread of a Dask worker) starts its own solver server once, on its first TCP run, and
keeps it and one connection for all its runs; `TcpController.reset` reconnects before every run, so no warm start
crosses from one run to the next and a run's result depends only on its spec: the same seeds give the same
figures serially, with `--jobs J` and on a cluster (only the measured times differ).

On Linux the server is started under ``setpriv --pdeathsig KILL`` (util-linux), so a worker that is killed takes
its server with it instead of leaving an orphan listening on loopback.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import functools
import hashlib
import json
import multiprocessing
import multiprocessing.util
import os
import shutil
import socket
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from atrgen.errors import AtrgenError, ConfigError
from atrgen.formation import FormationConfig

if TYPE_CHECKING:
    from atrgen.sim.runner import RunResult

__all__ = [
    "SolverSource",
    "RunSpec",
    "execute_run",
    "execute_run_metrics",
    "run_specs",
    "close_solvers",
    "solver_pids",
    "default_jobs",
    "file_digest",
    "TIMING_METRICS",
]

#: Metrics that are measured wall times: the only figures in which two runs of the same spec may differ.
TIMING_METRICS = ("total_time_s", "solve_time_ms", "step_time_ms")


def default_jobs() -> int:
    """The number of cores this process may use (the default of ``--jobs``)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@functools.lru_cache(maxsize=256)
def _digest_cached(path: str, mtime_ns: int, size: int) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def file_digest(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes (cached while its size and mtime stay the same)."""
    st = os.stat(path)
    return _digest_cached(str(path), st.st_mtime_ns, st.st_size)


@dataclass(frozen=True)
class SolverSource:
    """Where a TCP run gets its solver: a built crate directory or binary, or a running server.

    `binary_sha256` (set by `for_crate`) lets a worker check that the binary it sees at `crate_dir` is the one
    the client built, e.g. when the directory is on a shared filesystem of a cluster.
    """

    crate_dir: str | None = None
    server: tuple[str, int] | None = None
    binary_sha256: str | None = None

    def __post_init__(self) -> None:
        if (self.crate_dir is None) == (self.server is None):
            raise ConfigError(f"SolverSource: got {self!r}, expected exactly one of crate_dir or server")

    @classmethod
    def for_crate(cls, crate_dir: str | os.PathLike[str]) -> SolverSource:
        """The built crate at `crate_dir` (absolute, so workers in other directories find it), with its digest."""
        from atrgen.client import find_server_binary

        binary = find_server_binary(crate_dir)
        return cls(crate_dir=str(Path(crate_dir).resolve()), binary_sha256=file_digest(binary))


@dataclass(frozen=True)
class RunSpec:
    """Everything one closed-loop run needs; `key()` names its outcome.

    `case` is ``"1"``, ``"2"``, ``"3"`` (the fleet case; its obstacles come in `sim_options`) or the path of a
    trajectory file (.csv/.json). `sim_options` holds further keyword arguments of `simulate` as sorted
    ``(name, value)`` pairs (values must pickle). `labels` are extra columns for a campaign's results table and
    play no part in the run.
    """

    case: str
    seed: int
    controller: str = "tcp"
    config: FormationConfig = field(default_factory=FormationConfig)
    noise: bool = True
    sim_options: tuple[tuple[str, Any], ...] = ()
    solver: SolverSource | None = None
    labels: tuple[tuple[str, Any], ...] = ()
    # tcp, inprocess: every solve's starting penalty (None: the server's warm start)
    initial_penalty: float | None = None

    def __post_init__(self) -> None:
        if self.controller not in ("tcp", "inprocess", "ipopt"):
            raise ConfigError(f"controller: got {self.controller!r}, expected tcp, inprocess or ipopt")
        if self.controller in ("tcp", "inprocess") and self.solver is None:
            raise ConfigError(f"RunSpec: a {self.controller} run needs a solver (SolverSource), got none")
        if self.controller == "inprocess" and (self.solver is None or self.solver.crate_dir is None):
            raise ConfigError(
                "RunSpec: an inprocess run loads the crate's Python extension: its SolverSource "
                "needs a crate_dir, not a server"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed: got {self.seed!r}, expected an integer >= 0")
        object.__setattr__(self, "sim_options", tuple(sorted(self.sim_options)))

    @property
    def case_number(self) -> int | None:
        """1 or 2 for the thesis's cases, 3 for the fleet case, None for a trajectory file."""
        return int(self.case) if self.case in ("1", "2", "3") else None

    def identity(self) -> dict[str, Any]:
        """What decides the outcome of the run (not where the solver runs, nor the labels)."""
        return {
            "case": self.case,
            "case_sha256": None if self.case_number else file_digest(self.case),
            "seed": self.seed,
            "controller": self.controller,
            "config": self.config.to_dict(),
            "noise": self.noise,
            "sim_options": [[k, v] for k, v in self.sim_options],
            "initial_penalty": self.initial_penalty,
        }

    def key(self) -> str:
        """A short stable hash of `identity()`: the same spec gives the same key in any process, on any machine."""
        text = json.dumps(self.identity(), sort_keys=True, default=repr, separators=(",", ":"))
        return hashlib.sha256(text.encode("utf-8")).hexdigest()[:20]


# -- the worker side -------------------------------------------------------------------------------------------------

_local = threading.local()  # per thread: a Dask worker may run tasks in several threads; a connection is not shared
_started: list[Any] = []  # every (server, client) this process started, for close_solvers()
_started_lock = threading.Lock()
_exit_hooks: list[bool] = []  # non-empty once close_solvers is registered to run at exit


def _start_server(crate_dir: str) -> Any:
    from atrgen.client import SolverServer

    server = SolverServer(crate_dir, startup_timeout=30.0)
    setpriv = shutil.which("setpriv") if sys.platform.startswith("linux") else None
    if setpriv:
        # Killed with the thread that starts it (the worker's): no orphan server when a worker dies.
        server.args = [setpriv, "--pdeathsig", "KILL", "--", *server.args]
    return server.start()


def _tcp_client(source: SolverSource, poll_s: float | None) -> Any:
    from atrgen.client import SolverClient, find_server_binary

    polling: dict[str, Any] = {} if poll_s is None else {"poll_s": poll_s}
    if source.server is not None:
        client = SolverClient(*source.server, timeout=10.0, **polling)
        server = None
    else:
        assert source.crate_dir is not None
        binary = find_server_binary(source.crate_dir)
        if source.binary_sha256 is not None and file_digest(binary) != source.binary_sha256:
            raise AtrgenError(
                f"worker {socket.gethostname()}:{os.getpid()}: {binary} is not the solver the campaign built "
                f"(sha256 differs); workers need the crate directory on a shared filesystem, up to date"
            )
        server = _start_server(source.crate_dir)
        client = server.client(timeout=10.0, **polling)
    with _started_lock:
        if not _exit_hooks:
            atexit.register(close_solvers)
            # multiprocessing workers leave through os._exit, which skips atexit; Finalize runs there.
            multiprocessing.util.Finalize(None, close_solvers, exitpriority=10)
            _exit_hooks.append(True)
        _started.append((server, client))
    return client


def _controller(spec: RunSpec, poll_s: float | None) -> Any:
    from atrgen.sim.controllers import IpoptController, TcpController

    cache: dict[Any, Any] = _local.__dict__.setdefault("controllers", {})
    cfg_key = json.dumps(spec.config.to_dict(), sort_keys=True)
    key = (spec.controller, cfg_key, spec.solver, poll_s, spec.initial_penalty)
    if key not in cache:
        if spec.controller == "ipopt":
            cache[key] = IpoptController(spec.config)
        elif spec.controller == "inprocess":
            from atrgen.inprocess import load_solver
            from atrgen.sim.controllers import InProcessController

            assert spec.solver is not None and spec.solver.crate_dir is not None
            # One Solver per thread and spec, like one connection: warm starts never cross threads.
            cache[key] = InProcessController(load_solver(spec.solver.crate_dir), spec.config, spec.initial_penalty)
        else:
            assert spec.solver is not None
            clients: dict[Any, Any] = _local.__dict__.setdefault("clients", {})
            if (spec.solver, poll_s) not in clients:
                clients[spec.solver, poll_s] = _tcp_client(spec.solver, poll_s)
            cache[key] = TcpController(clients[spec.solver, poll_s], spec.config, spec.initial_penalty)
    return cache[key]


@functools.lru_cache(maxsize=32)
def _trajectory(case: str, ts: float, distance: float, digest: str | None) -> Any:
    from atrgen.sim.trajectories import load_trajectory, thesis_case

    if case in ("1", "2"):
        return thesis_case(int(case), ts, distance)
    return load_trajectory(Path(case), ts=ts)


def execute_run(spec: RunSpec, poll_s: float | None = None) -> RunResult:
    """Run `spec` in this process with this thread's solver (started on first use); the full `RunResult`.

    `poll_s` is the client's busy-poll time for a reply (`SolverClient`; None: its default).
    """
    from atrgen.sim.runner import simulate

    digest = None if spec.case_number else file_digest(spec.case)
    if spec.case == "3":
        from atrgen.sim.fleet import case3_trajectory

        traj = case3_trajectory(spec.config)
    else:
        traj = _trajectory(spec.case, spec.config.Ts, spec.config.l, digest)
    controller = _controller(spec, poll_s)
    return simulate(traj, controller, spec.config, seed=spec.seed, noise=spec.noise, **dict(spec.sim_options))


def execute_run_metrics(spec: RunSpec, poll_s: float | None = None) -> dict[str, Any]:
    """Run `spec` and return only what a results table needs: its key, its metrics and which worker ran it."""
    result = execute_run(spec, poll_s)
    return {"key": spec.key(), "metrics": result.metrics(), "worker": f"{socket.gethostname()}:{os.getpid()}"}


def solver_pids() -> list[int]:
    """Process ids of the solver servers this process started and still holds (to watch them from outside)."""
    with _started_lock:
        return [server.process.pid for server, _ in _started if server is not None and server.process is not None]


def close_solvers() -> None:
    """Stop every solver server this process started (idempotent; called at exit too)."""
    with _started_lock:
        started, _started[:] = list(_started), []
    for server, client in started:
        try:
            client.close()
        finally:
            if server is not None:
                server.stop()
    _local.__dict__.clear()


# -- the client side -------------------------------------------------------------------------------------------------


def _dask_client(cluster: Any) -> tuple[Any, bool]:
    """(a distributed.Client, whether we opened it): `cluster` is an address or a Client already."""
    try:
        import distributed
    except ImportError:
        raise ConfigError(
            "--cluster: needs the optional Dask dependencies, expected them installed (pip install 'atrgen[dask]')"
        ) from None
    if isinstance(cluster, distributed.Client):
        return cluster, False
    if not isinstance(cluster, str) or not cluster.startswith(("tcp://", "tls://", "ucx://", "inproc://")):
        raise ConfigError(f"--cluster: got {cluster!r}, expected a scheduler address like tcp://HOST:PORT")
    try:
        return distributed.Client(cluster, timeout="20s"), True
    except (OSError, TimeoutError) as err:
        raise AtrgenError(f"--cluster: cannot reach the Dask scheduler at {cluster} ({err})") from None


def run_specs(
    specs: Sequence[RunSpec],
    *,
    jobs: int = 1,
    cluster: Any = None,
    full_results: bool = False,
) -> Iterator[tuple[int, Any]]:
    """Run every spec; yields ``(index in specs, outcome)`` as runs finish (in any order).

    The outcome is a `RunResult` with `full_results`, else `execute_run_metrics`'s dict. ``jobs == 1`` runs in this
    process; ``jobs > 1`` in that many spawned worker processes; `cluster` (``tcp://HOST:PORT`` or a
    `distributed.Client`) on a Dask cluster instead. A run that fails stops the rest and raises here.
    """
    fn = execute_run if full_results else execute_run_metrics
    # Workers fill the cores: one spinning for its reply takes the CPU its own server or another worker needs
    # (measured: 2 workers on 2 cores do ~25 % more runs/s blocking in recv than busy-polling).
    worker_fn = functools.partial(fn, poll_s=0.0)
    if cluster is not None:
        yield from _run_on_dask(specs, worker_fn, cluster)
        return
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"--jobs: got {jobs!r}, expected an integer >= 1")
    if jobs == 1 or len(specs) <= 1:
        try:
            for i, spec in enumerate(specs):
                yield i, fn(spec)
        finally:
            close_solvers()
        return
    # spawn: a fresh interpreter per worker (no forked sockets, threads or server handles of this process).
    pool = cf.ProcessPoolExecutor(
        max_workers=min(jobs, len(specs)),
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_quit_quietly_on_interrupt,
    )
    try:
        futures = {pool.submit(worker_fn, spec): i for i, spec in enumerate(specs)}
        for future in cf.as_completed(futures):
            yield futures[future], future.result()
    finally:
        # Also on an error, Ctrl-C or a consumer that stops early: drop the queued runs, let the workers exit
        # (each stops its server on the way out).
        pool.shutdown(wait=True, cancel_futures=True)


def _quit_quietly_on_interrupt() -> None:
    """Worker initializer: a Ctrl-C (the terminal signals the whole process group) ends the worker at once, with
    the parent's exit code and no traceback of its own; the parent reports the interruption, and the worker's
    server goes with it (started under --pdeathsig)."""
    import signal

    signal.signal(signal.SIGINT, lambda _signum, _frame: os._exit(130))


def _run_on_dask(specs: Sequence[RunSpec], fn: Any, cluster: Any) -> Iterator[tuple[int, Any]]:
    from distributed import as_completed

    client, owned = _dask_client(cluster)
    try:
        # The run key as the task key: the scheduler holds each run once, and reschedules it when its worker dies.
        futures = {
            client.submit(fn, spec, key=f"atrgen-run-{spec.key()}", pure=False): i for i, spec in enumerate(specs)
        }
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:
            client.cancel(list(futures))
    finally:
        if owned:
            client.close()
