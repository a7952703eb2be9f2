"""Regenerate ``results/thesis81.md``: the thesis's comparison on the thesis81 scenario.

Settings: MaxVar 1 and 10 with the local reward (w = 0), and MaxVar 1 with the QoS reward
(w = 1; its w = 0 counterpart is the first setting). In each, the non-learned policies (stay,
greedy, plus-one, min-cost-flow, OAA) are evaluated and every learner (SMFU, fA+avg-flow,
fAfC-0, fAfC, AC, MCAC, CCAC; plus gA, rA and fAC for the convergence claim) trains for the
same wall-clock budget (``--clock cpu``: CPU budget, the fair measure while other jobs share
the machine), then is evaluated on the same episodes; learners of local rewards only reuse their
w = 0 policy in the w = 1 setting (w is not in their rewards). Each finished cell is a JSON
file (and a checkpoint) under ``--cells``; a rerun skips finished cells, so the table can run
in the background and resume after an interruption (an interrupted cell restarts).

    python benchmarks/thesis_table.py [--minutes 10] [--clock wall|cpu] [--episodes 96] [--cells results/thesis81_cells]
                                      [--workers N] [--address RAY]

``--workers N`` trains and evaluates N cells at once on Ray (``--clock cpu`` then keeps the
budgets fair).

Prints the table and one line per qualitative thesis result (SPEC §3, end) saying whether it
holds here; the last line, also the last line of the file, is
``thesis_claims_held=<k>/<n> mcac_vs_oaa=<r> fafc_minutes_to_95=<m>``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.outputs import write_text  # noqa: E402
from cdec_sumo.domains import make_domain  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.learn.commands import evaluate_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, map_jobs  # noqa: E402
from cdec_sumo.stats import t_halfwidth  # noqa: E402

SETTINGS = {  # name: (MaxVar, QoS weight w)
    "mv1_w0": (1.0, 0.0),
    "mv10_w0": (10.0, 0.0),
    "mv1_w1": (1.0, 1.0),
}
FIXED = ["stay", "greedy", "plus-one", "min-cost-flow", "oaa"]
LEARNERS = ["smfu", "fa-avg-flow", "fafc-0", "fafc", "ac", "mcac", "ccac"]
CONVERGENCE = ["ga", "ra", "fac"]  # only in mv1_w0
# Learners of local rewards only: the QoS weight w is not part of what they learn from, so their
# w = 1 cells evaluate the MaxVar-1 policy trained at w = 0 (same scenario otherwise).
LOCAL = ["smfu", "fa-avg-flow", "fafc-0", "fafc", "ac"]
LABEL = {"stay": "stay", "greedy": "greedy", "plus-one": "plus-one", "min-cost-flow": "min-cost-flow",
         "oaa": "OAA", "smfu": "SMFU", "fa-avg-flow": "fA+avg-flow", "fafc-0": "fAfC-0", "fafc": "fAfC",
         "ac": "AC", "mcac": "MCAC", "ccac": "CCAC", "ga": "gA", "ra": "rA", "fac": "fAC"}


def evaluate(domain, policy, episodes: int, seed: int, batch: int = 48) -> dict:
    """Per-episode totals -> mean and 95% CI of objective, profit, served rate, QoS shortfall."""
    scen = domain.scenario
    short: list[float] = []

    def shortfall(ro, _):  # unweighted QoS shortfall sum_z max(0, alpha d - nhat) over the QoS zones (Fig. 6.3c)
        nhat = np.stack([domain.incoming(ro.counts.n_sa[:, t]) for t in range(scen.horizon)], 1)
        dz = domain.zone_demand(ro.demand)
        short.extend((np.maximum(0.0, scen.qos_alpha * dz - nhat) * scen.qos_zones).sum((1, 2)))

    per_ep = evaluate_policy(domain, policy, episodes, seed, batch=batch, on_batch=shortfall)
    cols = {"objective": per_ep["objective"], "profit": per_ep["revenue"] - per_ep["move_cost"],
            "served_rate": per_ep["served"] / per_ep["requests"].clip(lower=1e-9), "qos_shortfall": short,
            "unserved": per_ep["unserved"]}
    out = {}
    for key, col in cols.items():
        v = np.asarray(col, float)
        out[key] = float(v.mean())
        out[key + "_ci95"] = float(t_halfwidth(v)) if len(v) > 1 else 0.0
    out["episodes"] = len(per_ep)
    return out


def train(name: str, domain, scen, minutes: float, seed: int, ckpt: Path, clock: str = "wall") -> tuple:
    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import save_checkpoint
    from cdec_sumo.learn.hparams import from_scenario
    from cdec_sumo.learn.loop import run

    learner = make_learner(name, domain, from_scenario(scen), seed)
    curve = []
    start = time.perf_counter()
    for m in run(learner, minutes=minutes, clock=clock):
        curve.append((m["cpu_s"] if clock == "cpu" else m["wall_s"], m["objective"]))
    wall = time.perf_counter() - start
    save_checkpoint(ckpt, learner, scen)
    return learner.as_policy(), curve, wall, learner.iteration


def cell(cells: Path, setting: str, policy: str, args) -> dict:
    path = cells / f"{setting}__{policy}.json"
    if path.exists():
        return json.loads(path.read_text())
    import torch

    torch.set_num_threads(1)  # the networks are small; a second thread only contends with the sampler
    max_var, w = SETTINGS[setting]
    scen = load_scenario(ROOT / "scenarios/thesis81", max_var=max_var, qos_weight=w)
    domain = make_domain(scen)
    result: dict = {"setting": setting, "policy": policy, "max_var": max_var, "w": w}
    t0 = time.perf_counter()
    if policy in FIXED:
        pol = make_policy(policy, scen, domain)
        episodes = args.oaa_episodes if policy == "oaa" else args.episodes
        result["train_wall_s"] = 0.0
    elif setting == "mv1_w1" and policy in LOCAL:
        trained = cell(cells, "mv1_w0", policy, args)  # the same learner: w is not in its rewards
        pol = make_policy(str(cells / f"mv1_w0__{policy}.pt"), scen, domain)
        result.update(train_wall_s=trained["train_wall_s"], iterations=trained["iterations"],
                      trained_in="mv1_w0")
        episodes = args.episodes
    else:
        print(f"[{setting}] training {LABEL[policy]} for {args.minutes:g} {args.clock} min ...", flush=True)
        pol, curve, wall, iters = train(policy, domain, scen, args.minutes, args.seed,
                                        cells / f"{setting}__{policy}.pt", args.clock)
        result.update(train_wall_s=wall, iterations=iters, curve=curve, clock=args.clock)
        episodes = args.episodes
    result.update(evaluate(domain, pol, episodes, args.seed + 1000))
    result["eval_wall_s"] = time.perf_counter() - t0 - result["train_wall_s"]
    write_text(path, json.dumps(result))
    print(f"[{setting}] {LABEL[policy]:<14} objective {result['objective']:.4g} ± {result['objective_ci95']:.2g}",
          flush=True)
    return result


def minutes_to_fraction(curve, fraction=0.95, window=10) -> float:
    """Training minutes until the smoothed objective first reaches ``fraction`` of its final value."""
    if not curve:
        return float("nan")
    wall = np.array([c[0] for c in curve])
    obj = np.array([c[1] for c in curve])
    w = max(1, min(window, len(obj) // 5 or 1))
    smooth = np.convolve(obj, np.ones(w) / w, mode="valid")
    final = smooth[-1]
    hit = np.flatnonzero(smooth >= fraction * final)
    return float(wall[hit[0] + w - 1] / 60.0) if len(hit) else float("nan")


def claims(res: dict) -> list[tuple[str, bool, str]]:
    def obj(s, p):
        return res[s][p]["objective"]

    out = []
    for s in ("mv1_w0", "mv10_w0"):
        worst = min(obj(s, "fafc"), obj(s, "fafc-0"))
        best_avg = max(obj(s, "smfu"), obj(s, "fa-avg-flow"))
        out.append((f"fAfC and fAfC-0 beat SMFU and fA+avg-flow at MaxVar {SETTINGS[s][0]:g}",
                    worst > best_avg, f"min(fAfC, fAfC-0) {worst:.4g} vs max(avg-flow) {best_avg:.4g}"))
    gap = {s: (min(obj(s, "fafc"), obj(s, "fafc-0")) - max(obj(s, "smfu"), obj(s, "fa-avg-flow")))
           / abs(max(obj(s, "smfu"), obj(s, "fa-avg-flow"))) for s in ("mv1_w0", "mv10_w0")}
    out.append(("fAfC's lead over the average-flow methods grows with MaxVar",
                gap["mv10_w0"] > max(gap["mv1_w0"], 0.0),
                f"relative gap {gap['mv1_w0']:+.1%} at MaxVar 1, {gap['mv10_w0']:+.1%} at MaxVar 10"))
    out.append(("closed-loop fAfC beats open-loop fAfC-0 at MaxVar 10",
                obj("mv10_w0", "fafc") > obj("mv10_w0", "fafc-0"),
                f"{obj('mv10_w0', 'fafc'):.4g} vs {obj('mv10_w0', 'fafc-0'):.4g}"))
    f = obj("mv1_w0", "fafc")
    alike = all(abs(obj("mv1_w0", a) - f) <= 0.05 * abs(f) for a in ("ga", "ra"))
    out.append(("fAfC, gA and rA converge alike (within 5%)", alike,
                f"fAfC {f:.4g}, gA {obj('mv1_w0', 'ga'):.4g}, rA {obj('mv1_w0', 'ra'):.4g}"))
    worse = all(obj("mv1_w0", a) < 0.95 * f for a in ("ac", "fac"))
    out.append(("AC and fAC fall short of fAfC at 8000 taxis (below 95%)", worse,
                f"AC {obj('mv1_w0', 'ac'):.4g}, fAC {obj('mv1_w0', 'fac'):.4g}"))
    m, c, fa = obj("mv1_w1", "mcac"), obj("mv1_w1", "ccac"), obj("mv1_w1", "fafc")
    out.append(("with the QoS reward MCAC ~ CCAC > fAfC", abs(m - c) <= 0.05 * abs(max(m, c)) and min(m, c) > fa,
                f"MCAC {m:.4g}, CCAC {c:.4g}, fAfC {fa:.4g} (fAfC/MCAC {fa / m:.0%}; thesis ~85%)"))
    for s, target in (("mv1_w0", 0.85), ("mv1_w1", 0.75)):
        r = max(obj(s, "mcac"), obj(s, "ccac")) / obj(s, "oaa")
        out.append((f"MCAC/CCAC reach >= {target:.0%} of OAA at w = {SETTINGS[s][1]:g} "
                    f"(thesis ~{'89' if s == 'mv1_w0' else '81'}%)", r >= target, f"{r:.1%}"))
    for a in ("mcac", "ccac"):
        s0, s1 = res["mv1_w0"][a], res["mv1_w1"][a]
        drop = 1 - s1["qos_shortfall"] / max(s0["qos_shortfall"], 1e-9)
        profit = s1["profit"] / s0["profit"]
        out.append((f"{LABEL[a]}: w 0 -> 1 cuts the QoS shortfall (>= 15%, thesis ~32%) at equal profit (>= 95%)",
                    drop >= 0.15 and profit >= 0.95, f"shortfall {-drop:+.0%}, profit x{profit:.3f}"))
    return out


def render(res: dict, claim_rows, last_line: str, minutes: float, clock: str) -> str:
    lines = ["# thesis81: collective RL against the baselines", "",
             f"Regenerate with `python benchmarks/thesis_table.py --minutes {minutes:g} --clock {clock}` "
             f"(every learner trains {minutes:g} {'CPU' if clock == 'cpu' else 'wall-clock'} minutes, one thread; "
             "cells cached in `results/thesis81_cells/`). Learners of local rewards only (SMFU, fA+avg-flow, "
             "fAfC-0, fAfC, AC) do not see w: their w = 1 rows evaluate the policy trained at w = 0. "
             "Learners start near \"stay\" (`init_noop_logit`), except rA, which starts uniform.",
             "Objective = revenue - move cost - QoS penalty per episode (mean ± 95% CI); "
             "QoS shortfall = sum over the 15 QoS zones of max(0, 0.95 d - nhat).", ""]
    for s, (mv, w) in SETTINGS.items():
        lines += [f"## MaxVar {mv:g}, w = {w:g}", "",
                  "| policy | objective | profit | served rate | QoS shortfall | train wall s | iterations |",
                  "|---|---|---|---|---|---|---|"]
        for p, r in res[s].items():
            lines.append(f"| {LABEL[p]} | {r['objective']:.4g} ± {r['objective_ci95']:.2g} | {r['profit']:.4g} | "
                         f"{r['served_rate']:.3f} | {r['qos_shortfall']:.4g} | {r['train_wall_s']:.0f} | "
                         f"{r.get('iterations', '-')} |")
        lines.append("")
    lines += ["## Thesis results (SPEC §3)", ""]
    lines += [f"- {'HOLDS' if ok else 'does not hold'}: {text} — {why}" for text, ok, why in claim_rows]
    lines += ["", last_line, ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="training budget per learner (default 10)")
    ap.add_argument("--episodes", type=int, default=96, help="evaluation episodes per cell (default 96)")
    ap.add_argument("--oaa-episodes", type=int, default=24, help="evaluation episodes of OAA (default 24)")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                    help="count the budget in wall-clock or CPU minutes (cpu: fair on a shared machine)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cells", default=str(ROOT / "results/thesis81_cells"))
    ap.add_argument("--out", default=str(ROOT / "results/thesis81.md"))
    ap.add_argument("--policies", nargs="*", default=None,
                    help="compute only these cells and stop, e.g. to warm the cache from a second process")
    ap.add_argument("--settings", nargs="*", default=None, choices=list(SETTINGS),
                    help="with --policies: only these settings")
    add_parallel_args(ap)
    args = ap.parse_args()
    cells = Path(args.cells)
    cells.mkdir(parents=True, exist_ok=True)
    wanted = [(s, p) for s in (args.settings or SETTINGS)
              for p in (args.policies or FIXED + LEARNERS + CONVERGENCE) if not (p in CONVERGENCE and s != "mv1_w0")]
    # The w = 1 cells of local-reward learners evaluate the w = 0 policy: those run after it.
    later = [(s, p) for s, p in wanted if s == "mv1_w1" and p in LOCAL]
    for wave in ([c for c in wanted if c not in later], later):
        todo = [(cells, s, p, args) for s, p in wave if not (cells / f"{s}__{p}.json").exists()]
        for _ in map_jobs(cell, todo, workers=args.workers, address=args.address, label="cells"):
            pass
    if args.policies:
        return
    res: dict = {s: {p: cell(cells, s, p, args) for p in FIXED + LEARNERS + (CONVERGENCE if s == "mv1_w0" else [])}
                 for s in SETTINGS}
    claim_rows = claims(res)
    held = sum(ok for _, ok, _ in claim_rows)
    ratio = max(res["mv1_w0"]["mcac"]["objective"], res["mv1_w0"]["ccac"]["objective"]) / \
        res["mv1_w0"]["oaa"]["objective"]
    to95 = minutes_to_fraction(res["mv1_w0"]["fafc"].get("curve", []))
    last = f"thesis_claims_held={held}/{len(claim_rows)} mcac_vs_oaa={ratio:.3f} fafc_minutes_to_95={to95:.2f}"
    text = render(res, claim_rows, last, args.minutes, args.clock)
    write_text(Path(args.out), text)
    print(text)


if __name__ == "__main__":
    main()
