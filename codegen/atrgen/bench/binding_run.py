"""`atrgen bench --workload binding`: the distance band active, atrgen (ALM, Gauss–Newton, penalty) vs OpEn.

The workload (`atrgen.bench.binding.binding_workload`) has two parts, replayed separately, and a third is the
case-2 replay of `atrgen bench` (warm, every solver at tolerance 1e-5) for the same peers:

* the generated instances (starts a few mm off the formation, about a third infeasible at the first stages),
  each solved cold: u = 0, y = 0, the initial penalty, for every solver alike;
* the first steps of the thesis-start closed loop (case 2, no localisation frames), warm-started as each
  solver's server does within a connection: atrgen from the previous solution and multipliers (and the
  previous penalty for the penalty form), Optimization Engine from the previous solution.

Peers, each with its best settings for this workload (docs/BENCHMARKS.md, "Binding band"): atrgen's default
(ALM on d² with the exact penalty, L-BFGS directions), the same with `gauss_newton = true` (PANOC's direction
from the stages' Gauss–Newton model, by a Riccati recursion), atrgen's penalty form with the ALM default's
tolerances and schedule, and Optimization Engine on the penalty form with the candidate settings in
`OPEN_CANDIDATES`, the one with the most solves within the targets being its "best". All run in-process (each
crate's replay program), in interleaved passes, each solve's time being its median over the passes.

The reference is IPOPT with the hard band, or the least violation first where it cannot satisfy it
(`IpoptReference`), from the same start (instances: u = 0; closed loop: IPOPT's previous answer). A solve is
judged by `binding.judge` (feasible: Converged, violation <= 1e-5 m, cost within 1e-3; infeasible: within
0.05 mm of the least violation at every stage, back in the band at the last). The problem is not convex: a
solve that fails against IPOPT's answer is judged again against IPOPT started from that solve's answer (its
basin), as tests/test_band.py does; both counts are printed.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from atrgen.bench import opengen_peer, stats
from atrgen.bench.binding import BINDING_INSTANCES, IpoptReference, ReferenceSolution, binding_workload, judge
from atrgen.bench.harness import CRATE_NAME, QUICK_EVERY, Run, build_atrgen, replay_interleaved
from atrgen.bench.records import write_workload
from atrgen.bench.workload import load_or_record, subset
from atrgen.errors import AtrgenError

Log = Callable[[str], None]

PENALTY_CRATE = CRATE_NAME + "_penalty"
#: atrgen's default with `[solver] gauss_newton = true`, built under its own name.
GAUSS_NEWTON_CRATE = CRATE_NAME + "_gauss_newton"
#: The third part: the recorded case-2 closed loop (`atrgen bench`'s workload), warm, at tolerance 1e-5.
CASE2 = "case-2 replay"
#: Optimization Engine's candidate settings (atrgen's SolverSettings names, over OpEn's defaults).
OPEN_CANDIDATES: dict[str, dict[str, Any]] = {
    # the ALM default's tolerances, penalty schedule and L-BFGS memory, on the penalty form
    "ALM default's schedule": {
        "tolerance": 1e-5,
        "initial_tolerance": 1e-5,
        "delta_tolerance": 5e-6,
        "initial_penalty": 1000.0,
        "penalty_update_factor": 10.0,
        "max_outer_iterations": 30,
        "lbfgs_memory": 30,
    },
    # OpEn's defaults at tolerance 1e-5, as `atrgen bench` times it on case 2
    "defaults, tolerance 1e-5": {"tolerance": 1e-5},
    # the README's advice before issue 14, at tolerance 1e-5
    "c0 100, x5, 20 outer": {
        "tolerance": 1e-5,
        "initial_tolerance": 1e-5,
        "initial_penalty": 100.0,
        "penalty_update_factor": 5.0,
        "max_outer_iterations": 20,
    },
}
#: atrgen's penalty form: the ALM default's schedule (its best on the binding instances, README table).
PENALTY_SETTINGS = OPEN_CANDIDATES["ALM default's schedule"]
#: Interleaved passes of every in-process replay.
REPEATS = 5


@dataclass
class PeerRun:
    """One solver's replay of both parts."""

    name: str
    solver: str
    binary: Path
    parts: dict[str, Any] = field(default_factory=dict)  # part -> Results


def _digest(params: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(params, dtype="<f8").tobytes()).hexdigest()[:16]


def references(
    ipopt: IpoptReference, inst: np.ndarray, loop: np.ndarray, cache: Path, log: Log
) -> dict[str, list[ReferenceSolution]]:
    """IPOPT's answer to every problem: instances from u = 0, the closed loop from IPOPT's previous answer.

    Kept in `cache` (an .npz named by the workload's hash), as IPOPT at tolerance 1e-12 is the slow part.
    """
    path = cache / f"binding_reference_{_digest(np.vstack([inst, loop]))}.npz"
    n_u = ipopt.problem.n_u
    if path.exists():
        data = np.load(path)
        out: dict[str, list[ReferenceSolution]] = {}
        for part, params in (("instances", inst), ("closed loop", loop)):
            key = part.replace(" ", "_")
            u_all = data[key]
            refs = []
            for u, p in zip(u_all, params, strict=True):
                cost, dist, viol = ipopt.evaluate(u, p)
                refs.append(ReferenceSolution(u, cost, dist, viol, bool(viol.max() <= 1e-9)))
            out[part] = refs
        return out
    t0 = time.perf_counter()
    log(f"IPOPT references for {inst.shape[0] + loop.shape[0]} problems (cached in {path}) ...")
    zeros = np.zeros(n_u)
    refs_inst = [ipopt.solve(p, u0=zeros) for p in inst]
    refs_loop = []
    guess = zeros
    for p in loop:
        r = ipopt.solve(p, u0=guess)
        refs_loop.append(r)
        guess = r.u
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, instances=np.array([r.u for r in refs_inst]), closed_loop=np.array([r.u for r in refs_loop]))
    log(f"IPOPT references done in {time.perf_counter() - t0:.0f} s")
    return {"instances": refs_inst, "closed loop": refs_loop}


def chained_references(ipopt: IpoptReference, params: np.ndarray, cache: Path, log: Log) -> list[ReferenceSolution]:
    """IPOPT along a closed-loop replay, each solve started from IPOPT's previous answer (cached as .npz)."""
    path = cache / f"case2_reference_{_digest(params)}.npz"
    if path.exists():
        out = []
        for u, p in zip(np.load(path)["u"], params, strict=True):
            cost, dist, viol = ipopt.evaluate(u, p)
            out.append(ReferenceSolution(u, cost, dist, viol, bool(viol.max() <= 1e-9)))
        return out
    t0 = time.perf_counter()
    log(f"IPOPT references for the {params.shape[0]} case-2 steps (cached in {path}) ...")
    refs, guess = [], np.zeros(ipopt.problem.n_u)
    for p in params:
        r = ipopt.solve(p, u0=guess)
        refs.append(r)
        guess = r.u
    np.savez(path, u=np.array([r.u for r in refs]))
    log(f"IPOPT references done in {time.perf_counter() - t0:.0f} s")
    return refs


def verdicts(
    ipopt: IpoptReference, params: np.ndarray, refs: list[ReferenceSolution], res: Any
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """(ok against IPOPT's answer, ok against IPOPT's answer in the solve's own basin, worst figures)."""
    n = params.shape[0]
    ok = np.zeros(n, bool)
    ok_basin = np.zeros(n, bool)
    worst = {"max_violation_feasible_m": 0.0, "max_excess_infeasible_m": 0.0, "max_cost_gap_feasible": -np.inf}
    for k in range(n):
        u = res.solutions[k]
        cost, _, viol = ipopt.evaluate(u, params[k])
        v = judge(refs[k], res.exit_status[k], cost, viol)
        ok[k] = ok_basin[k] = v.ok
        if not v.ok:
            local = judge(ipopt.solve(params[k], u0=u), res.exit_status[k], cost, viol)
            ok_basin[k] = local.ok
        if v.feasible:
            worst["max_violation_feasible_m"] = max(worst["max_violation_feasible_m"], v.max_violation)
            worst["max_cost_gap_feasible"] = max(worst["max_cost_gap_feasible"], v.cost_gap)
        else:
            worst["max_excess_infeasible_m"] = max(worst["max_excess_infeasible_m"], v.violation_excess)
    return ok, ok_basin, worst


def run_binding_bench(
    out_dir: Path,
    crates_dir: Path = Path("generated"),
    include_open: bool = True,
    quick: bool = False,
    log: Log = print,
    table_out: Log | None = None,
) -> dict[str, Any]:
    """Replay the binding workload through every peer; writes DIR/bench_binding.json and DIR/bench_binding.md."""
    from atrgen.bench.formulation import bench_problem
    from atrgen.formation import FormationConfig, formation_solver_settings
    from atrgen.settings import SolverSettings

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    work = out_dir / "work"
    work.mkdir(parents=True, exist_ok=True)
    params, meta = binding_workload()
    inst, loop = params[:BINDING_INSTANCES], params[BINDING_INSTANCES:]
    if quick:
        inst, loop = inst[::5], loop[:100]
    case2_all, _ = load_or_record(out_dir, log=log)
    case2 = subset(case2_all, QUICK_EVERY) if quick else case2_all
    parts = {"instances": (inst, "cold"), "closed loop": (loop, "warm"), CASE2: (case2, "warm")}
    for part, (p, _) in parts.items():
        write_workload(work / f"{part.replace(' ', '_')}.f64", p)
    log(
        f"binding workload: {inst.shape[0]} instances (cold) + {loop.shape[0]} thesis-start closed-loop steps "
        f"(warm); and the case-2 replay, {case2.shape[0]} steps (warm)"
    )

    ipopt = IpoptReference()
    refs = references(ipopt, inst, loop, out_dir, log)
    refs[CASE2] = chained_references(ipopt, case2, out_dir, log)

    peers: list[PeerRun] = []
    log("building atrgen's default (ALM band), the same with Gauss–Newton directions, and its penalty form ...")
    alm = build_atrgen(crates_dir / "bench" / CRATE_NAME, log, python=False)
    peers.append(PeerRun("atrgen ALM (default)", "atrgen", alm["bench_binary"]))
    gn_cfg = FormationConfig(solver=formation_solver_settings(gauss_newton=True))
    gn = build_atrgen(
        crates_dir / "bench" / GAUSS_NEWTON_CRATE, log, python=False, config=gn_cfg, name=GAUSS_NEWTON_CRATE
    )
    peers.append(PeerRun("atrgen ALM, Gauss–Newton", "atrgen", gn["bench_binary"]))
    pen_cfg = FormationConfig(distance_constraint="penalty", solver=formation_solver_settings(**PENALTY_SETTINGS))
    pen = build_atrgen(crates_dir / "bench" / PENALTY_CRATE, log, python=False, config=pen_cfg, name=PENALTY_CRATE)
    peers.append(PeerRun("atrgen penalty", "atrgen", pen["bench_binary"]))
    skipped: dict[str, str] = {}
    if not include_open:
        skipped["OpEn"] = "disabled (--no-open)"
    elif not opengen_peer.available():
        skipped["OpEn"] = "opengen not installed (pip install 'atrgen[bench]')"
    else:
        problem = bench_problem()
        for k, (label, overrides) in enumerate(OPEN_CANDIDATES.items()):
            settings = {**SolverSettings().to_dict(), **overrides}
            log(f"building Optimization Engine ({label}) ...")
            ob = opengen_peer.build(
                problem, settings, crates_dir / "bench_open", name=f"{opengen_peer.OPEN_NAME}_binding{k}", log=log
            )
            peers.append(PeerRun(f"OpEn penalty, {label}", "OpEn", ob["bench_binary"]))

    log(f"in-process replays ({REPEATS} interleaved passes each) ...")
    for part, (_, mode) in parts.items():
        wl = work / f"{part.replace(' ', '_')}.f64"
        no_args: tuple[str, ...] = ()
        jobs = [(Run(pr.name, pr.solver, "in-process", mode, None, pr.name), pr.binary, mode, no_args) for pr in peers]
        replay_interleaved(jobs, wl, work, repeats=REPEATS)
        for (run, *_), pr in zip(jobs, peers, strict=True):
            pr.parts[part] = run.results

    log("judging every solve against IPOPT ...")
    summary: dict[str, Any] = {}
    for pr in peers:
        summary[pr.name] = {}
        for part, (p, mode) in parts.items():
            res = pr.parts[part]
            ok, ok_basin, worst = verdicts(ipopt, p, refs[part], res)
            feas = np.array([r.feasible for r in refs[part]])
            summary[pr.name][part] = {
                "start": mode,
                "wall": stats.time_summary(res.wall_s),
                "wall_feasible": stats.time_summary(res.wall_s[feas]) if feas.any() else None,
                "wall_infeasible": stats.time_summary(res.wall_s[~feas]) if (~feas).any() else None,
                "iterations": stats.iteration_summary(res.inner_iterations),
                "not_converged": int(sum(s != "Converged" for s in res.exit_status)),
                "solves": int(p.shape[0]),
                "feasible": int(feas.sum()),
                "ok": int(ok.sum()),
                "ok_feasible": int(ok[feas].sum()),
                "ok_infeasible": int(ok[~feas].sum()),
                "ok_in_own_basin": int(ok_basin.sum()),
                "ok_mask": ok_basin.tolist(),
                **worst,
            }
    # OpEn's best settings for each part: the most solves within the targets, then the lowest median.
    open_names = [pr.name for pr in peers if pr.solver == "OpEn"]
    best_open = best_per_part(summary, open_names, list(parts))
    for pr in peers:
        for part in parts:
            s = summary[pr.name][part]
            best = best_open[part]
            s["best_open"] = pr.name == best
            if best is None or pr.solver == "OpEn":
                s["ratio_open_over_this_median"] = None
                s["ratio_open_over_this_median_both_ok"] = None
                continue
            o = summary[best][part]
            s["ratio_open_over_this_median"] = stats.ratio(o["wall"]["median_us"], s["wall"]["median_us"])
            theirs = next(q for q in peers if q.name == best).parts[part].wall_s
            s["ratio_open_over_this_median_both_ok"], s["both_ok"] = stats.ratio_where_both_ok(
                theirs, pr.parts[part].wall_s, o["ok_mask"], s["ok_mask"]
            )
    table = format_binding_table(summary, skipped)
    doc = {
        "command": "atrgen bench --workload binding" + (" --quick" if quick else "") + f" --out {out_dir}",
        "workload": meta,
        "quick": quick,
        "repeats": REPEATS,
        "best_open": best_open,
        "open_candidates": OPEN_CANDIDATES,
        "penalty_settings": PENALTY_SETTINGS,
        "load_average": os.getloadavg(),
        "runs": {
            name: {part: {k: v for k, v in s.items() if k != "ok_mask"} for part, s in by_part.items()}
            for name, by_part in summary.items()
        },
        "skipped": skipped,
        "total_s": time.perf_counter() - t_start,
    }
    (out_dir / "bench_binding.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out_dir / "bench_binding.md").write_text(table)
    (table_out or log)(table)
    log(f"bench_binding.json and bench_binding.md written to {out_dir}; total {doc['total_s']:.0f} s")
    if not summary:
        raise AtrgenError("binding benchmark: no peer was replayed")
    return doc


def best_per_part(summary: dict[str, Any], names: list[str], parts: list[str]) -> dict[str, str | None]:
    """For each part, the peer among `names` with the most solves within the targets (in its own basin),
    then the lowest median time; None when `names` is empty."""
    best: dict[str, str | None] = {}
    for part in parts:

        def rank(name: str, part: str = part) -> tuple[int, float]:
            s = summary[name][part]
            return int(s["ok_in_own_basin"]), -float(s["wall"]["median_us"])

        best[part] = max(names, key=rank, default=None)
    return best


def _ms(us: float) -> str:
    return f"{us / 1e3:.3f}" if us < 1e4 else f"{us / 1e3:.1f}"


def format_binding_table(summary: dict[str, Any], skipped: dict[str, str]) -> str:
    """Markdown: per part and peer, times (ms), accuracy against IPOPT, ratio of medians vs OpEn's best."""
    head = (
        "| part | peer | median ms | p99 ms | max ms | feasible / infeasible median ms | within targets "
        "(own basin) | feasible ok | infeasible ok | not converged | max viol. feasible [mm] | "
        "max excess infeasible [mm] | OpEn / this, median (all; both within targets) |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    for name, by_part in summary.items():
        for part, s in by_part.items():
            w = s["wall"]
            fi = "/".join(
                "—" if s[key] is None else _ms(s[key]["median_us"]) for key in ("wall_feasible", "wall_infeasible")
            )
            if s.get("ratio_open_over_this_median") is None:
                ratio = "OpEn's best here" if s["best_open"] else "—"
            else:
                both = s["ratio_open_over_this_median_both_ok"]
                both_txt = "—" if both is None else f"{both:.1f}× on {s['both_ok']}"
                ratio = f"{s['ratio_open_over_this_median']:.1f}×; {both_txt}"
            rows.append(
                f"| {part} | {name} | {_ms(w['median_us'])} | {_ms(w['p99_us'])} | {_ms(w['max_us'])} | {fi} | "
                f"{s['ok']}/{s['solves']} ({s['ok_in_own_basin']}) | {s['ok_feasible']}/{s['feasible']} | "
                f"{s['ok_infeasible']}/{s['solves'] - s['feasible']} | {s['not_converged']} | "
                f"{1e3 * s['max_violation_feasible_m']:.4f} | {1e3 * s['max_excess_infeasible_m']:.4f} | {ratio} |"
            )
    for name, why in skipped.items():
        rows.append(f"| | {name} | skipped: {why} |" + " |" * 10)
    return head + "\n".join(rows) + "\n"
