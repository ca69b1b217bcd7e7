"""Campaign files, run keys, the resume log, the per-run table and the noise scale, without cargo."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from sim_helpers import ReferenceFollower

from atrgen.cli import atrgen
from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig
from atrgen.sim.campaign import ResultLog, load_campaign, plan_runs
from atrgen.sim.parallel import RunSpec, SolverSource
from atrgen.sim.runner import simulate
from atrgen.sim.table import flatten, write_csv
from atrgen.sim.trajectories import thesis_case

CRATE_SOURCE = SolverSource(server=("127.0.0.1", 1))  # never contacted: these tests only plan runs


def test_estimate_error_grows_linearly_with_the_noise_scale():
    # With feed-forward inputs the motion does not depend on the noise, and the filter (A = B = C = I) is linear
    # in it while its gains do not depend on the measurements: scaling every noise draw by s scales the estimate
    # error by s. Exactly so for the localisation of the standing robots (no odometry); once they move, the
    # covariance grows with the *measured* arc length, a second-order effect of the noise.
    traj = thesis_case(1)
    runs = {s: simulate(traj, ReferenceFollower(), seed=4, noise_scale=s, max_steps=300) for s in (1.0, 2.5)}
    e1, e25 = (runs[s].estimates - runs[s].states for s in (1.0, 2.5))
    assert np.max(np.abs(e1[:, [0, 1, 3, 4]])) > 1e-4  # there is noise to scale
    np.testing.assert_allclose(e25[0], 2.5 * e1[0], rtol=0, atol=1e-12)  # rounding only
    np.testing.assert_allclose(e25, 2.5 * e1, rtol=0, atol=1e-3 * np.max(np.abs(e25)))
    np.testing.assert_array_equal(runs[1.0].states, simulate(traj, ReferenceFollower(), seed=4, max_steps=300).states)
    assert runs[2.5].metrics()["noise_scale"] == 2.5
    with pytest.raises(ConfigError, match="noise_scale: got 0, expected a number > 0"):
        simulate(traj, ReferenceFollower(), noise_scale=0)


def test_run_key_names_what_decides_the_outcome():
    a = RunSpec(case="1", seed=3, solver=CRATE_SOURCE, sim_options=(("noise_scale", 1.0),))
    same = RunSpec(
        case="1",
        seed=3,
        solver=SolverSource(crate_dir="/elsewhere"),
        sim_options=(("noise_scale", 1.0),),
        labels=(("case", "one"),),
    )
    assert a.key() == same.key() and len(a.key()) == 20  # where the solver runs and table labels do not count
    for other in (
        RunSpec(case="1", seed=4, solver=CRATE_SOURCE, sim_options=(("noise_scale", 1.0),)),
        RunSpec(case="2", seed=3, solver=CRATE_SOURCE, sim_options=(("noise_scale", 1.0),)),
        RunSpec(case="1", seed=3, solver=CRATE_SOURCE, sim_options=(("noise_scale", 2.0),)),
        RunSpec(
            case="1", seed=3, solver=CRATE_SOURCE, sim_options=(("noise_scale", 1.0),), config=FormationConfig(q=50.0)
        ),
        RunSpec(case="1", seed=3, controller="ipopt", sim_options=(("noise_scale", 1.0),)),
    ):
        assert other.key() != a.key()
    with pytest.raises(ConfigError, match="a tcp run needs a solver"):
        RunSpec(case="1", seed=0)


def test_trajectory_file_content_is_part_of_the_key(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("one\n")
    spec = RunSpec(case=str(path), seed=0, controller="ipopt")
    before = spec.key()
    path.write_text("other\n")
    assert spec.key() != before


def _write(tmp_path, text, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_grid_times_settings_times_seeds(tmp_path):
    (tmp_path / "line.csv").write_text("x\n")
    (tmp_path / "strong.toml").write_text("q = 200.0\n")
    path = _write(
        tmp_path,
        """
seeds = [5, 7]
[defaults]
localisation_steps = 20
[grid]
noise_scale = [0.5, 2.0]
controller = ["tcp", "ipopt"]
[[settings]]
case = "1"
[[settings]]
case = "line.csv"
config = "strong.toml"
""",
    )
    campaign = load_campaign(path)
    assert campaign.seeds == (5, 7) and len(campaign.settings) == 2 * 2 * 2 and campaign.n_runs == 16
    settings = [dict(s) for s in campaign.settings]
    assert {s["case"] for s in settings} == {"1", str((tmp_path / "line.csv").resolve())}
    assert all(s["localisation_steps"] == 20 for s in settings)
    from atrgen.sim.campaign import campaign_configs, config_key

    configs = campaign_configs(campaign)
    assert len(configs) == 2  # the built-in config and strong.toml, for the tcp settings
    planned = plan_runs(campaign, {key: CRATE_SOURCE for key in configs})
    assert len(planned) == 16 and len({p.spec.key() for p in planned}) == 16
    strong = [p for p in planned if dict(p.label)["config"] == "strong.toml"]
    assert strong and all(p.spec.config.q == 200.0 for p in strong)
    assert config_key(strong[0].spec.config) != config_key(FormationConfig())
    # Names say what varies across the campaign, nothing else.
    assert planned[0].setting_name == "case=1 config=default controller=tcp noise_scale=0.5"


@pytest.mark.parametrize(
    "text, message",
    [
        ("runz = 3\n", "unknown key(s) ['runz']"),
        ("[grid]\nnoise_scale = 2.0\n", "grid.noise_scale: got 2.0, expected a non-empty list"),
        ("[grid]\nnoise_scale = [1.0, -1.0]\n", "grid.noise_scale: got -1.0, expected a number > 0"),
        ("[grid]\nspeed = [1]\n", "grid.speed: unknown setting"),
        ('[defaults]\ncase = "4"\n', "defaults.case: got '4', expected 1, 2, 3 or an existing"),
        ('[[settings]]\ncontroller = "acados"\n', "settings[0].controller: got 'acados', expected tcp or ipopt"),
        ('[[settings]]\nconfig = "none.toml"\n', "settings[0].config: got 'none.toml', expected an existing"),
        ("seeds = [1, 1]\n", "seeds: got [1, 1], expected each seed once"),
        ("seeds = [1]\nruns = 2\n", "seeds: given together with runs/seed"),
        ("runs = 0\n", "runs: got 0, expected an integer >= 1"),
        (
            '[[settings]]\ndisturbance = ["push 1cm"]\n',
            "--disturbance 'push 1cm': kind 'push 1cm', expected push or slip",
        ),
        ('name = "open\n', "is not valid TOML"),
        ("name = 3\n", "name: got 3, expected a string"),
    ],
)
def test_bad_campaign_files_are_named(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        plan_runs(load_campaign(path), {})
    assert message in str(err.value)


def test_cli_campaign_reports_a_bad_file_as_a_usage_error(tmp_path):
    path = _write(tmp_path, "[grid]\nnoise_scale = [0]\n")
    res = CliRunner().invoke(atrgen, ["campaign", str(path), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and "grid.noise_scale: got 0, expected a number > 0" in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)


def test_result_log_appends_once_per_key_and_drops_a_cut_line(tmp_path):
    path = tmp_path / "runs.jsonl"
    log = ResultLog(path)
    assert log.add({"key": "a", "metrics": {"x": 1.0}}) and log.add({"key": "b", "metrics": {"x": float("nan")}})
    assert not log.add({"key": "a", "metrics": {"x": 2.0}})  # a run recorded twice is kept once
    with path.open("ab") as fh:
        fh.write(b'{"key": "c", "metr')  # the process died while writing
    again = ResultLog(path)
    assert set(again.records) == {"a", "b"} and again.records["b"]["metrics"]["x"] is None
    assert again.add({"key": "c", "metrics": {}})
    lines = path.read_text().splitlines()
    assert [json.loads(line)["key"] for line in lines] == ["a", "b", "c"]
    path.write_text("not json\n")
    with pytest.raises(ConfigError, match="line 1 is not a run record"):
        ResultLog(path)


def test_per_run_csv_loads_with_numpy_as_numbers(tmp_path):
    runs = [
        {
            "seed": 0,
            "reached_goal": True,
            "max_traj_error_m": [0.1, 0.2],
            "solve_time_ms": {"p99": 0.5},
            "exit_status": {"Converged": 10},
            "trajectory": "case 1 (straight line)",
        },
        {
            "seed": 1,
            "reached_goal": False,
            "max_traj_error_m": [0.3, float("nan")],
            "solve_time_ms": {"p99": 0.25},
            "exit_status": {"Converged": 8, "NotConvergedIterations": 2},
            "trajectory": "x",
        },
    ]
    assert flatten(runs[0])["max_traj_error_m_2"] == 0.2
    path = write_csv(tmp_path / "runs.csv", runs, first=("seed",))
    table = np.genfromtxt(path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert list(table["seed"]) == [0, 1] and list(table["reached_goal"]) == [1, 0]
    assert table["max_traj_error_m_1"][1] == 0.3 and np.isnan(table["max_traj_error_m_2"][1])
    assert list(table["exit_status_NotConvergedIterations"]) == [0, 2]  # a count a run never had is 0
    assert table["solve_time_ms_p99"][1] == 0.25 and table["trajectory"][0] == "case 1 (straight line)"


def test_a_disturbance_axis_reaches_every_run_of_its_setting(tmp_path):
    push = "push:robot=2,size=0.01,dir=-90,step=400"
    path = _write(
        tmp_path,
        f"""
seeds = [0, 1]
[defaults]
controller = "ipopt"
[grid]
disturbance = [[], ["{push}"]]
""",
    )
    planned = plan_runs(load_campaign(path), {})
    assert len(planned) == 4 and len({p.spec.key() for p in planned}) == 4
    with_push = [p for p in planned if dict(p.spec.sim_options).get("disturbances") == (push,)]
    without = [p for p in planned if "disturbances" not in dict(p.spec.sim_options)]
    assert len(with_push) == 2 and len(without) == 2
    assert {dict(p.label)["disturbance"] for p in with_push} == {push}


def test_case_3_runs_with_its_own_config_person_and_waiting_reference(tmp_path):
    from atrgen.sim.campaign import campaign_configs, config_key
    from atrgen.sim.fleet import case3_config, case3_run_options

    path = _write(tmp_path, 'seeds = [0, 1]\n[grid]\ncase = ["1", "3"]\n')
    campaign = load_campaign(path)
    configs = campaign_configs(campaign)
    cfg = case3_config()
    assert set(configs) == {config_key(FormationConfig()), config_key(cfg)}  # a solver for each
    planned = plan_runs(campaign, {key: CRATE_SOURCE for key in configs})
    fleet = [p for p in planned if p.spec.case == "3"]
    assert len(fleet) == 2 and [p.spec.seed for p in fleet] == [0, 1]
    assert all(p.spec.config == cfg and dict(p.label)["case"] == "3" for p in fleet)
    # What `atrgen sim --case 3` passes to every run: the person and the planner's reference.
    expected = case3_run_options(cfg)
    for p in fleet:
        options = dict(p.spec.sim_options)
        assert options["obstacles"] == expected["obstacles"] and options["reference"] == "planner"
    assert all("obstacles" not in dict(p.spec.sim_options) for p in planned if p.spec.case == "1")
    assert planned[0].setting_name == "case=1" and fleet[0].setting_name == "case=3"


@pytest.mark.parametrize(
    "text, message",
    [
        (
            '[defaults]\ncase = "3"\ndisturbance = ["push:robot=4,size=0.01,step=5"]\n',
            "defaults.disturbance: --disturbance 'push:robot=4,size=0.01,dir=90,step=5': robot=4, expected 1..3 "
            "(robots = 3 in case 3's config 'case3.toml')",
        ),
        (
            '[grid]\ndisturbance = [[], ["slip:robot=3,wheel=left,size=0.01,duration=0.1,step=5"]]\n',
            "grid.disturbance: --disturbance 'slip:robot=3,wheel=left,size=0.01,duration=0.1,step=5,b=0.3': "
            "robot=3, expected 1 or 2 (robots = 2 in the built-in config)",
        ),
        (
            '[[settings]]\ncase = "3"\n[[settings]]\ncase = "1"\nconfig = "fleet.toml"\n'
            'disturbance = ["push:robot=5,size=0.01,step=5"]\n',
            "settings[1].disturbance: --disturbance 'push:robot=5,size=0.01,dir=90,step=5': robot=5, expected 1..4 "
            "(robots = 4 in config 'fleet.toml')",
        ),
        ('[[settings]]\ncase = "3"\nconfig = "two.toml"\n', "settings[0].config: obstacles = 0, expected 1 for case 3"),
        (
            '[defaults]\ncase = "3"\nconfig = "bad.toml"\n',
            "defaults.config: FormationConfig.N: got 0, expected an integer in [1, 1000]",
        ),
    ],
)
def test_a_setting_is_checked_against_its_config(tmp_path, text, message):
    (tmp_path / "two.toml").write_text("N = 10\n")
    (tmp_path / "bad.toml").write_text("N = 0\n")
    (tmp_path / "fleet.toml").write_text("robots = 4\nformation = [[0.0, 0.0], [0.5, 0.0], [0.5, 0.5], [0.0, 0.5]]\n")
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_campaign(path)
    assert message in str(err.value)
    res = CliRunner().invoke(atrgen, ["campaign", str(path), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit) and message in res.output
    assert not (tmp_path / "out").exists()  # refused before any solver is built
