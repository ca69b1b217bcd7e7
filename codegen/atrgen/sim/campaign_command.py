"""`atrgen campaign SWEEP.toml`: a Monte Carlo campaign from the command line (registered on the `atrgen` group).

Solvers: every formation config the campaign's TCP settings use is built here, once, before any run
(`generated/atr_formation` for the built-in config, as `atrgen build` makes it; `generated/atr_fleet3` for case
3's own config, as `atrgen sim --case 3` makes it; `generated/atr_formation_<hash>` for the others), and the
workers receive the crate's absolute path and its binary's SHA-256. On a Dask cluster the path must be on a
filesystem the workers share (as on most clusters); a worker that sees a different binary there refuses to run
rather than give figures of another solver. Building on each worker instead would need a Rust toolchain on every
node and minutes of CPU per node and config before the first run.
"""

from __future__ import annotations

import hashlib
import io
import json
import sys
from pathlib import Path
from typing import Any

import click

from atrgen.console import Console, quiet_option
from atrgen.errors import ConfigError

__all__ = ["campaign_command"]


def _check_crate_matches(crate: Path, cfg: Any) -> None:
    """The crate given with --crate must fit `cfg`: its atrgen.json's formation record (written by `atrgen build`)
    and solver settings equal the config's, and its parameter vector has the config's length."""
    try:
        manifest = json.loads((crate / "atrgen.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        raise ConfigError(
            f"--crate: {str(crate)!r} has no readable atrgen.json, expected a crate from `atrgen build`"
        ) from None

    def plain(v: Any) -> Any:
        return json.loads(json.dumps(v))

    built = (manifest.get("problem") or {}).get("formation")
    wanted = {k: v for k, v in cfg.to_dict().items() if k != "solver"}
    n_p = (manifest.get("dimensions") or {}).get("n_p")
    if (
        (built is not None and plain(built) != plain(wanted))
        or manifest.get("solver_settings") != plain(cfg.solver.to_dict())
        or n_p != cfg.n_parameters
    ):
        raise ConfigError(
            f"--crate: {str(crate)!r} was not built from the built-in formation config, expected one "
            f"made by a plain `atrgen build`"
        )


def _solvers(campaign: Any, crate: Path | None, console: Console) -> dict[str, Any]:
    """config_key -> SolverSource for every config the TCP settings use, built here if out of date."""
    from atrgen.formation import FormationConfig
    from atrgen.sim.campaign import campaign_configs, config_key
    from atrgen.sim.command import DEFAULT_CRATE, build_default_solver
    from atrgen.sim.fleet import CASE3_CRATE, CASE3_NAME, case3_config
    from atrgen.sim.parallel import SolverSource

    default_key = config_key(FormationConfig())
    case3_key = config_key(case3_config())
    solvers = {}
    for key, (cfg, _toml_path) in campaign_configs(campaign).items():
        if key == default_key and crate is not None:
            _check_crate_matches(crate, cfg)
            solvers[key] = SolverSource.for_crate(crate)
            continue
        name = None
        if key == default_key:
            out_dir = DEFAULT_CRATE
        elif key == case3_key:  # the crate `atrgen sim --case 3` builds and uses
            out_dir, name = CASE3_CRATE, CASE3_NAME
        else:
            out_dir = Path("generated") / f"atr_formation_{_short_hash(key)}"
        solvers[key] = SolverSource.for_crate(build_default_solver(cfg, console, out_dir, name=name))
    return solvers


def _short_hash(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:10]


@click.command("campaign")
@click.argument("campaign_file", metavar="CAMPAIGN", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="Directory for runs.jsonl, results.csv, summary.csv and the plots [default: out/campaign/FILE-STEM].",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    help="Worker processes on this machine, each with its own solver [default: the number of cores].",
)
@click.option(
    "--cluster",
    metavar="tcp://HOST:PORT",
    help="Run on this Dask scheduler's workers instead (needs `pip install 'atrgen[dask]'`; paths shared).",
)
@click.option(
    "--crate",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="A built crate for the settings with the built-in formation config (instead of generated/atr_formation).",
)
@quiet_option
def campaign_command(
    campaign_file: Path,
    out_dir: Path | None,
    jobs: int | None,
    cluster: str | None,
    crate: Path | None,
    quiet: bool,
) -> None:
    """Run a Monte Carlo campaign: every setting of CAMPAIGN (a TOML file) with every seed.

    CAMPAIGN lists what varies (case 1, 2, 3 or trajectory file, seeds, noise scale, formation config, controller) as a
    [grid] of lists and/or [[settings]] (the format: README.md, "Many runs"). Each finished run is appended to
    OUT/runs.jsonl at once, so an interrupted campaign continues where it stopped when the same command is run
    again. Writes OUT/results.csv (one row per run, every metric), OUT/summary.csv (one row per setting, also
    printed) and plots across the sweep.

    \b
    Examples:
      atrgen campaign sweep.toml --jobs 2
      atrgen campaign sweep.toml --cluster tcp://10.0.0.5:8786 --out /shared/out/sweep
    """
    from atrgen.sim.campaign import ResultLog, load_campaign, plan_runs, run_campaign
    from atrgen.sim.campaign_report import format_summary, write_campaign_report
    from atrgen.sim.command import _check_out_dir
    from atrgen.sim.parallel import default_jobs

    if cluster is not None and jobs is not None:
        raise ConfigError("--jobs: given with --cluster, expected one of them (a cluster has its own workers)")
    campaign = load_campaign(campaign_file)
    out_dir = out_dir or Path("out") / "campaign" / campaign_file.stem
    _check_out_dir(out_dir)
    planned = plan_runs(campaign, _solvers(campaign, crate, Console(quiet)))
    log = ResultLog(out_dir / "runs.jsonl")
    already = sum(p.spec.key() in log for p in planned)
    where = f"Dask cluster {cluster}" if cluster else f"{jobs or default_jobs()} worker(s)"
    if already:
        click.echo(f"{campaign.name}: {already} of {len(planned)} runs already in {log.path}, resuming", err=True)
    interrupted = False
    with click.progressbar(
        length=len(planned),
        label=f"{campaign.name}: {len(planned)} runs on {where}",
        file=io.StringIO() if quiet else sys.stderr,
        show_eta=True,
    ) as bar:
        bar.update(already)
        try:
            run_campaign(planned, log, jobs=jobs or default_jobs(), cluster=cluster, on_record=lambda _: bar.update(1))
        except KeyboardInterrupt:
            interrupted = True
    summary, files = write_campaign_report(planned, log.records, out_dir, campaign.name)
    recorded = sum(p.spec.key() in log for p in planned)
    click.echo(
        f"{campaign.name}: {recorded} of {len(planned)} runs recorded; wrote "
        f"{', '.join(f.name for f in files)} in {out_dir}",
        err=True,
    )
    click.echo(format_summary(summary))
    if interrupted:
        click.echo("interrupted: run the same command again to run the rest", err=True)
        sys.exit(130)
