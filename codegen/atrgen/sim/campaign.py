"""Monte Carlo campaigns: a TOML file says what varies, every run is recorded once, a rerun resumes.

A campaign file (paths in it are relative to the file)::

    name = "noise sweep"            # optional, for titles
    seeds = [0, 1, 2, 3]            # or: runs = 4 (and seed = 0): seeds seed .. seed + runs - 1

    [defaults]                      # what every setting starts from (these are the built-in defaults)
    case = "1"                      # "1", "2", "3" (the fleet) or a trajectory file (.csv/.json)
    controller = "tcp"              # tcp (the generated solver) or ipopt
    noise = true
    noise_scale = 1.0               # multiplies the sensors' noise standard deviations
    localisation_steps = 100
    config = ""                     # formation TOML (N, Ts, weights, ...); "" = the built-in one (case 3: its own)
    disturbance = []                # texts of `atrgen sim --disturbance`, e.g. ["push:robot=2,size=0.01,step=400"]

    [grid]                          # every combination of these lists ...
    noise_scale = [0.5, 1.0, 2.0]

    [[settings]]                    # ... for each of these settings (default: one, the defaults)
    case = "1"
    [[settings]]
    case = "short.csv"

Case 3 runs as `atrgen sim --case 3` does: with `atrgen.sim.fleet.CASE3_TOML` unless the setting names a config,
the person and the planner's waiting reference (`case3_run_options`). A disturbance must name one of the robots
of its setting's config.

Each (setting, seed) is one run with a `RunSpec`; its key (a hash of everything that decides its outcome) is
written with its metrics as one line of ``OUT/runs.jsonl`` when it finishes, by this process only, in one append.
A rerun reads the file and runs only the keys not in it, so an interrupted campaign (Ctrl-C, a lost worker, a
crash) resumes where it stopped and no run is recorded twice; a half-written last line is dropped.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import toml

from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig
from atrgen.sim.parallel import RunSpec, SolverSource, run_specs
from atrgen.sim.report import without_nan

__all__ = [
    "AXES",
    "Campaign",
    "PlannedRun",
    "load_campaign",
    "config_key",
    "disturbance_options",
    "setting_config",
    "plan_runs",
    "ResultLog",
    "run_campaign",
]

#: What a setting may set, with its default.
AXES: dict[str, Any] = {
    "case": "1",
    "controller": "tcp",
    "noise": True,
    "noise_scale": 1.0,
    "localisation_steps": 100,
    "config": "",
    "disturbance": [],
}
_TOP_KEYS = ("name", "seeds", "runs", "seed", "defaults", "grid", "settings")


def disturbance_options(texts: Sequence[str]) -> dict[str, Any]:
    """The `simulate` keywords for a setting's `disturbance` list: the texts of `atrgen sim --disturbance`,
    checked here (a ConfigError naming the text) so a bad one costs no solver build and no run."""
    if not texts:
        return {}
    from atrgen.sim.disturbances import as_disturbances

    as_disturbances(texts)
    return {"disturbances": tuple(texts)}


def config_key(cfg: FormationConfig) -> str:
    """Canonical text of a formation config: equal for configs that build the same solver."""
    return json.dumps(cfg.to_dict(), sort_keys=True)


@dataclass(frozen=True)
class Campaign:
    """A parsed campaign file: its settings (each a full dict of `AXES`) and the seeds each is run with."""

    name: str
    path: Path
    settings: tuple[tuple[tuple[str, Any], ...], ...]
    seeds: tuple[int, ...]

    @property
    def n_runs(self) -> int:
        """Runs the campaign asks for in all."""
        return len(self.settings) * len(self.seeds)


def _check_value(name: str, value: Any, where: str, base: Path) -> Any:
    """One axis value checked and normalised (paths made absolute); ConfigError naming it otherwise."""
    field = f"{where}.{name}"
    if name == "case":
        text = str(value).strip() if isinstance(value, (str, int)) and not isinstance(value, bool) else None
        if text in ("1", "2", "3"):
            return text
        if not text or not (base / text).is_file():
            raise ConfigError(f"{field}: got {value!r}, expected 1, 2, 3 or an existing .csv/.json trajectory file")
        return str((base / text).resolve())
    if name == "controller":
        if value not in ("tcp", "ipopt"):
            raise ConfigError(f"{field}: got {value!r}, expected tcp or ipopt")
        return value
    if name == "noise":
        if not isinstance(value, bool):
            raise ConfigError(f"{field}: got {value!r}, expected true or false")
        return value
    if name == "noise_scale":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < 1e6:
            raise ConfigError(f"{field}: got {value!r}, expected a number > 0 (1 = the thesis's sensor noise)")
        return float(value)
    if name == "localisation_steps":
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(f"{field}: got {value!r}, expected an integer >= 0")
        return value
    if name == "config":
        if value == "":
            return ""
        if not isinstance(value, str) or not (base / value).is_file():
            raise ConfigError(f'{field}: got {value!r}, expected an existing formation TOML file or ""')
        return str((base / value).resolve())
    if name == "disturbance":
        if not isinstance(value, list) or not all(isinstance(t, str) for t in value):
            raise ConfigError(f"{field}: got {value!r}, expected a list of disturbance texts")
        disturbance_options(value)  # refused here, before any solver is built, if it cannot be run
        return tuple(value)
    raise ConfigError(f"{field}: unknown setting, expected one of {sorted(AXES)}")


def setting_config(setting: Mapping[str, Any]) -> tuple[FormationConfig, str]:
    """The formation config a setting runs with, and where it comes from (for messages): its `config` file, else
    case 3's own (`CASE3_TOML`, as `atrgen sim --case 3` takes it) or the built-in one."""
    if setting["config"]:
        return FormationConfig.from_toml(setting["config"]), f"config {Path(setting['config']).name!r}"
    if setting["case"] == "3":
        from atrgen.sim.fleet import CASE3_TOML, case3_config

        return case3_config(), f"case 3's config {CASE3_TOML.name!r}"
    return FormationConfig(), "the built-in config"


def _check_setting(setting: Mapping[str, Any], origins: Mapping[str, str]) -> None:
    """What a setting's values can only be checked against together, before any solver is built: its
    disturbances name robots of its config, and case 3's config takes the person. `origins` names the field each
    value was set in."""
    if not setting["disturbance"] and setting["case"] != "3":
        return
    try:
        cfg, where = setting_config(setting)
    except ConfigError as err:
        raise ConfigError(f"{origins['config']}: {err}") from None
    if setting["disturbance"]:
        from atrgen.sim.disturbances import as_disturbances, check_robots

        try:
            check_robots(as_disturbances(setting["disturbance"]), cfg.robots, where)
        except ConfigError as err:
            raise ConfigError(f"{origins['disturbance']}: {err}") from None
    if setting["case"] == "3":
        from atrgen.sim.fleet import case3_run_options

        case3_run_options(cfg, origins["config"] if setting["config"] else origins["case"])


def _table(data: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: got {value!r}, expected a table")
    return dict(value)


def _seeds(data: Mapping[str, Any]) -> tuple[int, ...]:
    if "seeds" in data:
        if "runs" in data or "seed" in data:
            raise ConfigError("seeds: given together with runs/seed, expected one way of naming the seeds")
        seeds = data["seeds"]
        if (
            not isinstance(seeds, list)
            or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds)
        ):
            raise ConfigError(f"seeds: got {seeds!r}, expected a non-empty list of integers >= 0")
        if len(set(seeds)) != len(seeds):
            raise ConfigError(f"seeds: got {seeds!r}, expected each seed once")
        return tuple(seeds)
    runs, first = data.get("runs", 1), data.get("seed", 0)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigError(f"runs: got {runs!r}, expected an integer >= 1")
    if isinstance(first, bool) or not isinstance(first, int) or first < 0:
        raise ConfigError(f"seed: got {first!r}, expected an integer >= 0")
    return tuple(range(first, first + runs))


def load_campaign(path: Path) -> Campaign:
    """Read and check a campaign file (see the module docstring); ConfigError naming the field otherwise."""
    path = Path(path)
    try:
        data = toml.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"CAMPAIGN: got {str(path)!r}, expected an existing TOML file") from None
    except (toml.TomlDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"CAMPAIGN: {str(path)!r} is not valid TOML ({err})") from None
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ConfigError(f"{path.name}: unknown key(s) {unknown}, expected only {list(_TOP_KEYS)}")
    base = path.parent
    defaults = dict(AXES)
    defaults["case"] = _check_value("case", AXES["case"], "defaults", base)
    defaults["disturbance"] = ()
    for name, value in _table(data, "defaults").items():
        defaults[name] = _check_value(name, value, "defaults", base)
    grid = _table(data, "grid")
    axes: list[tuple[str, list[Any]]] = []
    for name, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid.{name}: got {values!r}, expected a non-empty list of values")
        if name == "disturbance" and not all(isinstance(v, list) for v in values):
            raise ConfigError(f"grid.disturbance: got {values!r}, expected a list of lists of disturbance texts")
        axes.append((name, [_check_value(name, v, "grid", base) for v in values]))
    entries = data.get("settings", [{}])
    if not isinstance(entries, list) or not entries or not all(isinstance(e, Mapping) for e in entries):
        raise ConfigError(f"settings: got {entries!r}, expected an array of tables ([[settings]])")
    settings: list[tuple[tuple[str, Any], ...]] = []
    for i, entry in enumerate(entries):
        base_setting = dict(defaults)
        origins = {name: f"defaults.{name}" for name in AXES}
        for name, value in entry.items():
            base_setting[name] = _check_value(name, value, f"settings[{i}]", base)
            origins[name] = f"settings[{i}].{name}"
        origins.update({name: f"grid.{name}" for name, _ in axes})
        for combo in itertools.product(*(values for _, values in axes)):
            setting = dict(base_setting)
            setting.update({name: value for (name, _), value in zip(axes, combo, strict=True)})
            _check_setting(setting, origins)
            frozen = tuple(sorted(setting.items()))
            if frozen not in settings:
                settings.append(frozen)
    name = data.get("name", path.stem)
    if not isinstance(name, str):
        raise ConfigError(f"name: got {name!r}, expected a string")
    return Campaign(name=name, path=path.resolve(), settings=tuple(settings), seeds=_seeds(data))


def _label(setting: Mapping[str, Any], base: Path) -> dict[str, Any]:
    """The setting as results-table columns: paths shown relative to the campaign file where they can be."""

    def short(p: str) -> str:
        try:
            return os.path.relpath(p, base)
        except ValueError:
            return p

    case = setting["case"]
    return {
        "case": case if case in ("1", "2", "3") else short(case),
        "config": short(setting["config"]) if setting["config"] else "default",
        "controller": setting["controller"],
        "noise": setting["noise"],
        "noise_scale": setting["noise_scale"] if setting["noise"] else 0.0,
        "localisation_steps": setting["localisation_steps"] if setting["noise"] else 0,
        "disturbance": "; ".join(setting["disturbance"]),
    }


@dataclass(frozen=True)
class PlannedRun:
    """One run of a campaign: its spec, its results-table columns and its setting's short name."""

    spec: RunSpec
    label: tuple[tuple[str, Any], ...]
    setting_name: str


def campaign_configs(campaign: Campaign) -> dict[str, tuple[FormationConfig, str]]:
    """The formation configs the campaign's TCP settings need: config_key -> (config, TOML path or "")."""
    out: dict[str, tuple[FormationConfig, str]] = {}
    for setting in campaign.settings:
        s = dict(setting)
        if s["controller"] != "tcp":
            continue
        cfg = setting_config(s)[0]
        out.setdefault(config_key(cfg), (cfg, s["config"]))
    return out


def plan_runs(campaign: Campaign, solvers: Mapping[str, SolverSource]) -> list[PlannedRun]:
    """Every run of the campaign, setting by setting, seed by seed; `solvers` maps config_key -> solver."""
    runs = []
    configs: dict[tuple[str, bool], FormationConfig] = {}
    case3_options: dict[str, dict[str, Any]] = {}
    labels = [_label(dict(setting), campaign.path.parent) for setting in campaign.settings]
    # A setting is named by what varies across the campaign (box-plot labels, summary rows); no commas, which
    # numpy's genfromtxt cannot read inside quotes.
    varying = [k for k in labels[0] if len({str(lab[k]) for lab in labels}) > 1]
    for setting, label_dict in zip(campaign.settings, labels, strict=True):
        s = dict(setting)
        name = " ".join(f"{k}={label_dict[k]}" for k in varying) or "all runs"
        which = (s["config"], s["case"] == "3")  # "" is case 3's own config there, the built-in one elsewhere
        if which not in configs:
            configs[which] = setting_config(s)[0]
        cfg = configs[which]
        source = None
        if s["controller"] == "tcp":
            source = solvers.get(config_key(cfg))
            if source is None:
                raise ConfigError(f"config: no solver built for {s['config'] or 'the built-in config'}")
        options = {"localisation_steps": s["localisation_steps"], "noise_scale": s["noise_scale"]}
        options.update(disturbance_options(s["disturbance"]))
        if s["case"] == "3":  # the person and the waiting reference, as `atrgen sim --case 3` runs it
            from atrgen.sim.fleet import case3_run_options

            key = config_key(cfg)
            if key not in case3_options:
                case3_options[key] = case3_run_options(cfg, "config")
            options.update(case3_options[key])
        label = tuple(label_dict.items())
        for seed in campaign.seeds:
            spec = RunSpec(
                case=s["case"],
                seed=seed,
                controller=s["controller"],
                config=cfg,
                noise=s["noise"],
                sim_options=tuple(options.items()),
                solver=source,
                labels=label,
            )
            runs.append(PlannedRun(spec, label, name))
    return runs


class ResultLog:
    """The append-only record of finished runs (JSON lines), written by one process."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.records: dict[str, dict[str, Any]] = {}
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        data = self.path.read_bytes()
        complete = data[: data.rfind(b"\n") + 1]  # a line cut by a crash has no newline: drop it
        if len(complete) != len(data):
            with self.path.open("r+b") as fh:
                fh.truncate(len(complete))
        for number, line in enumerate(complete.splitlines(), 1):
            try:
                record = json.loads(line)
                key = record["key"]
            except (ValueError, KeyError, TypeError):
                raise ConfigError(
                    f"{self.path}: line {number} is not a run record; move the file away to start the campaign afresh"
                ) from None
            self.records.setdefault(key, record)

    def __contains__(self, key: str) -> bool:
        return key in self.records

    def add(self, record: dict[str, Any]) -> bool:
        """Append `record` (once per key); False when its key was already recorded."""
        if record["key"] in self.records:
            return False
        line = (json.dumps(without_nan(record), separators=(",", ":"), sort_keys=True) + "\n").encode("utf-8")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)  # one append of the whole line
            os.fsync(fd)
        finally:
            os.close(fd)
        self.records[record["key"]] = record
        return True


def run_campaign(
    planned: Sequence[PlannedRun],
    log: ResultLog,
    *,
    jobs: int = 1,
    cluster: Any = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> int:
    """Run the planned runs not yet in `log`, recording each as it finishes; returns how many were run here."""
    todo = [p for p in planned if p.spec.key() not in log]
    done = 0
    outcomes: Iterator[tuple[int, Any]] = run_specs([p.spec for p in todo], jobs=jobs, cluster=cluster)
    try:
        for i, outcome in outcomes:
            record = {
                "key": outcome["key"],
                "label": dict(todo[i].label),
                "metrics": outcome["metrics"],
                "worker": outcome["worker"],
            }
            if log.add(record):
                done += 1
            if on_record is not None:
                on_record(record)
    finally:
        close = getattr(outcomes, "close", None)
        if close is not None:
            close()  # stop the workers now, also when a callback or Ctrl-C ends the loop early
    return done
