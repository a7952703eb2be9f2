"""Regenerate ``results/thesis81.md``: the thesis's taxi comparison (§5.6.1, §6.4.1) on thesis81.

Three phases, every piece a cached cell (a JSON file, and a checkpoint for a trained policy,
under ``--cells``), so the table runs in the background, on several processes, and resumes
after an interruption (an interrupted cell restarts):

1. **Tuning, on scenarios/thesis81-dev only.** Every learner gets the same search: two
   settings of its step size (``SEARCH``), each trained ``--minutes`` CPU minutes (seed 0) and
   evaluated; the better one is that learner's setting on thesis81. Learners of local rewards
   are tuned at w = 0, those of global rewards (MCAC, CCAC, vanilla AC, fAfC-g) at w = 1.
2. **Rules** (stay, greedy, plus-one, min-cost-flow, OAA) evaluated on thesis81 in every setting.
3. **Learners** trained on thesis81 with the tuned settings: ``SEEDED`` learners on 3 training
   seeds (``--seeds``), the others on one; at MaxVar 1, 3, 5, 7, 10 (w = 0: fAfC, fAfC-0,
   fA+avg-flow; the middle MaxVars on ``--sweep-seeds`` seeds) and at w = 1 and 10 (MCAC,
   CCAC, fAfC-g, vanilla AC). Learners of local rewards do not see w: their w = 1, 10 rows
   evaluate the policy trained at w = 0. fAfC-g at w = 0 is fAfC (no global reward to share).

Evaluation uses common random numbers: episode k of every policy sees the same demand (chunks
of 16 episodes, each chunk one seeded run; OAA, which plans every period, runs the first chunk
only, and is compared on those episodes). Each claim is decided by a 95% t-interval on a
difference: per training seed against a rule (paired by episode), Welch over training seeds
between two learners. A claim holds when the interval is above zero, fails when below, and is
"not shown" when it covers zero. ``stay`` is run through the ratio claims as a sanity row.

    python benchmarks/thesis_table.py [--minutes 2] [--workers 2] [--cells results/thesis81_cells]

Last line (also of the file): ``thesis_claims_held=<k>/<n> claims_not_shown=<u> stay_passes=<s>
mcac_vs_oaa=<r>``. Figures: ``results/thesis81_maxvar.png`` (the MaxVar sweep) and
``results/thesis81_curves.png`` (objective against CPU minutes, mean and range over seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.domains import make_domain  # noqa: E402
from cdec_sumo.learn.commands import evaluate_policy  # noqa: E402
from cdec_sumo.outputs import write_text  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, map_jobs  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.stats import mean_ci, welch  # noqa: E402

TEST, DEV = "thesis81", "thesis81-dev"
FIXED = ["stay", "greedy", "plus-one", "min-cost-flow", "oaa"]
SEEDED = ["fafc", "fafc-0", "fa-avg-flow", "ac", "mcac", "ccac", "fafc-g", "vanilla-ac"]
ONCE = ["smfu", "ga", "ra", "fac"]
GLOBAL = ["mcac", "ccac", "fafc-g", "vanilla-ac"]  # learn from the global reward (chapter 6)
LOCAL = [p for p in SEEDED + ONCE if p not in GLOBAL]
SWEEP = ["fafc", "fafc-0", "fa-avg-flow"]  # Fig. 5.3/5.4
MAXVARS = [1, 3, 5, 7, 10]
WEIGHTS = [0, 1, 10]
# The default 1e-2 (hparams.py) and a larger step: budgets of minutes favour larger steps.
_LR = [{"lr_actor": 1e-2, "lr_critic": 1e-2}, {"lr_actor": 3e-2, "lr_critic": 3e-2}]
SEARCH = {p: _LR for p in SEEDED + ONCE}
SEARCH["smfu"] = [{"smfu_step": 0.05}, {"smfu_step": 0.2}]  # SMFU has no gradient step; its mixing step
CHUNK = 16  # episodes per common-random-number chunk
LABEL = {"stay": "stay", "greedy": "greedy", "plus-one": "plus-one", "min-cost-flow": "min-cost-flow",
         "oaa": "OAA", "smfu": "SMFU", "fa-avg-flow": "fA+avg-flow", "fafc-0": "fAfC-0", "fafc": "fAfC",
         "fafc-g": "fAfC-g", "ac": "AC", "vanilla-ac": "vanilla AC", "mcac": "MCAC", "ccac": "CCAC",
         "ga": "gA", "ra": "rA", "fac": "fAC"}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One unit of work: a policy in one setting of one scenario (a training seed and an
    hyper-parameter choice for a learner; ``source``: the cell whose checkpoint it evaluates)."""

    scenario: str
    max_var: float
    w: float
    policy: str
    seed: int = 0
    tag: str = "-"  # "-" rules, "c0"/"c1" tuning candidates, "best" the tuned setting
    source: "Cell | None" = None

    @property
    def key(self) -> str:
        return f"{self.scenario}__mv{self.max_var:g}_w{self.w:g}__{self.policy}__{self.tag}__s{self.seed}"


def _scenario(cell: Cell):
    return load_scenario(ROOT / "scenarios" / cell.scenario, max_var=float(cell.max_var), qos_weight=float(cell.w))


def evaluate(domain, policy, chunks: int, eval_seed: int) -> dict:
    """Per-episode objective, profit, served rate and QoS shortfall, ``chunks`` x 16 episodes."""
    scen = domain.scenario
    short: list[float] = []

    def shortfall(ro, _):  # sum over the QoS zones of max(0, alpha d - nhat) (Fig. 6.3c)
        nhat = np.stack([domain.incoming(ro.counts.n_sa[:, t]) for t in range(scen.horizon)], 1)
        dz = domain.zone_demand(ro.demand)
        short.extend((np.maximum(0.0, scen.qos_alpha * dz - nhat) * scen.qos_zones).sum((1, 2)))

    parts = [evaluate_policy(domain, policy, CHUNK, eval_seed + k, batch=CHUNK, on_batch=shortfall)
             for k in range(chunks)]
    import pandas as pd

    ep = pd.concat(parts, ignore_index=True)
    return {"objective": ep["objective"].tolist(), "profit": (ep["revenue"] - ep["move_cost"]).tolist(),
            "served_rate": (ep["served"] / ep["requests"].clip(lower=1e-9)).tolist(),
            "qos_shortfall": [float(x) for x in short]}


def hp_for(cell: Cell, cells: Path):
    from cdec_sumo.learn.hparams import from_scenario

    hp = from_scenario(_scenario(cell))
    if cell.tag.startswith("c"):
        choice = SEARCH[cell.policy][int(cell.tag[1:])]
    else:
        choice = best_choice(cell.policy, cells)
    return dataclasses.replace(hp, **choice), choice


def tuning_cells(policy: str) -> list[Cell]:
    w = 1.0 if policy in GLOBAL else 0.0
    return [Cell(DEV, 1.0, w, policy, 0, f"c{k}") for k in range(len(SEARCH[policy]))]


def best_choice(policy: str, cells: Path) -> dict:
    """The tuning candidate with the higher mean objective on thesis81-dev."""
    scores = [np.mean(load(cells, c)["objective"]) for c in tuning_cells(policy)]
    return SEARCH[policy][int(np.argmax(scores))]


def load(cells: Path, cell: Cell) -> dict:
    return json.loads((cells / f"{cell.key}.json").read_text())


def run_cell(cells: Path, cell: Cell, args) -> dict:
    path = cells / f"{cell.key}.json"
    if path.exists():
        return json.loads(path.read_text())
    import torch

    torch.set_num_threads(1)  # the networks are small; a second thread only contends with the sampler
    scen = _scenario(cell)
    domain = make_domain(scen)
    out: dict = {**dataclasses.asdict(cell), "source": cell.source.key if cell.source else None}
    if cell.policy in FIXED:
        pol = make_policy(cell.policy, scen, domain)
    elif cell.source is not None:
        pol = make_policy(str(cells / f"{cell.source.key}.pt"), scen, domain)
        out.update({k: v for k, v in load(cells, cell.source).items() if k in ("hp", "iterations", "curve", "train_s")})
    else:
        from cdec_sumo.learn.algorithms import make_learner
        from cdec_sumo.learn.checkpoint import save_checkpoint
        from cdec_sumo.learn.loop import run

        hp, choice = hp_for(cell, cells)
        learner = make_learner(cell.policy, domain, hp, cell.seed)
        curve = [(m["cpu_s"], m["objective"]) for m in run(learner, minutes=args.minutes, clock="cpu")]
        save_checkpoint(cells / f"{cell.key}.pt", learner, scen)
        pol = learner.as_policy()
        out.update(hp=choice, iterations=learner.iteration, curve=curve, train_s=curve[-1][0] if curve else 0.0,
                   minutes=args.minutes)
    t0 = time.process_time()
    chunks = 1 if cell.policy == "oaa" else (1 if cell.scenario == DEV else args.chunks)
    out.update(evaluate(domain, pol, chunks, args.eval_seed))
    out["eval_cpu_s"] = time.process_time() - t0
    write_text(path, json.dumps(out))
    m, h = mean_ci(out["objective"])
    print(f"[{cell.key}] objective {m:.4g} ± {h:.2g}", flush=True)
    return out


# ---------------------------------------------------------------------------- the plan
def plan(args) -> list[list[Cell]]:
    """The cells in waves: each wave needs only the cells of earlier waves."""
    seeds = list(range(args.seeds))
    tuning = [c for p in SEEDED + ONCE for c in tuning_cells(p)]
    rules = [Cell(TEST, mv, 0.0, p) for mv in MAXVARS for p in FIXED if p != "oaa" or mv in (1, 10)]
    rules += [Cell(TEST, 1.0, w, p) for w in WEIGHTS[1:] for p in FIXED]
    # The cells the claims decide on first, the middle of the MaxVar sweep (a figure) last.
    train = [Cell(TEST, 1.0, 0.0, p, s, "best") for p in SEEDED if p not in ("fafc-g", "vanilla-ac") for s in seeds]
    train += [Cell(TEST, 1.0, 0.0, p, 0, "best") for p in ONCE]
    train += [Cell(TEST, 1.0, 1.0, p, s, "best") for p in ("mcac", "ccac", "fafc-g", "vanilla-ac") for s in seeds]
    train += [Cell(TEST, 10.0, 0.0, p, s, "best") for p in SWEEP for s in seeds]
    train.append(Cell(TEST, 10.0, 0.0, "smfu", 0, "best"))
    train += [Cell(TEST, 1.0, 10.0, p, s, "best") for p in ("mcac", "ccac", "fafc-g") for s in seeds]
    train += [Cell(TEST, mv, 0.0, p, s, "best") for mv in MAXVARS[1:-1] for p in SWEEP for s in range(args.sweep_seeds)]
    reuse = [Cell(TEST, 1.0, w, p, s, "best", Cell(TEST, 1.0, 0.0, p, s, "best"))
             for w in WEIGHTS[1:] for p in ("fafc", "ac") for s in seeds]
    return [tuning + rules, train, reuse]


def policy_runs(cells: Path, mv: float, w: float, policy: str, seeds: int) -> list[dict]:
    """The finished cells of ``policy`` in a setting, one per training seed (rules: one)."""
    if policy == "fafc-g" and w == 0:
        policy = "fafc"  # no global reward to share: the same algorithm
    out = []
    for s in range(seeds if policy not in FIXED else 1):
        for cell in (Cell(TEST, mv, w, policy, s, "-" if policy in FIXED else "best"),
                     Cell(TEST, mv, w, policy, s, "best", Cell(TEST, 1.0, 0.0, policy, s, "best"))):
            if (cells / f"{cell.key}.json").exists():
                out.append(load(cells, cell))
                break
    return out


# ---------------------------------------------------------------------------- claims
class Results:
    """The finished cells by (MaxVar, w, policy), with the comparisons the claims need."""

    def __init__(self, cells: Path, seeds: int):
        self.cells, self.seeds = cells, seeds

    def runs(self, mv, w, p, key="objective") -> list[np.ndarray]:
        return [np.asarray(r[key], float) for r in policy_runs(self.cells, mv, w, p, self.seeds)]

    def mean(self, mv, w, p, key="objective") -> float:
        runs = self.runs(mv, w, p, key)
        return float(np.mean([r.mean() for r in runs])) if runs else float("nan")

    def diff(self, a: tuple, b: tuple, scale: float = 1.0, key: str = "objective") -> tuple[float, float, float]:
        """``mean(a) - scale * mean(b)`` and its 95% interval, on the episodes both ran."""
        ra, rb = self.runs(*a, key=key), self.runs(*b, key=key)
        if not ra or not rb:
            return float("nan"), float("nan"), float("nan")
        n = min(min(len(x) for x in ra), min(len(x) for x in rb))
        ra, rb = [x[:n] for x in ra], [scale * x[:n] for x in rb]
        if len(ra) == 1 and len(rb) == 1:  # one run each: paired by episode
            m, h = mean_ci(ra[0] - rb[0])
            return m, m - h, m + h
        if len(rb) == 1 or len(ra) == 1:  # seeds against one run: per seed, paired by episode
            one, many, sign = (rb[0], ra, 1) if len(rb) == 1 else (ra[0], rb, -1)
            m, h = mean_ci([sign * (x.mean() - one.mean()) for x in many])
            return m, m - h, m + h
        return welch([x.mean() for x in ra], [x.mean() for x in rb])


def verdict(lo: float, hi: float) -> str:
    if not np.isfinite(lo):
        return "not run"
    return "HOLDS" if lo > 0 else "does not hold" if hi < 0 else "not shown"


def claims(R: Results) -> tuple[list[tuple[str, str, str]], list[tuple[str, str, str]]]:
    """The thesis's claims on the taxi problem, each (text, verdict, evidence), and the sanity
    rows: the ratio claims with ``stay`` in place of the learner."""
    out: list[tuple[str, str, str]] = []

    def name(a, b):  # a policy's label, with its setting where the two compared differ in it
        tag = (f" (MaxVar {a[0]:g})" if a[0] != b[0] else "") + (f" (w = {a[1]:g})" if a[1] != b[1] else "")
        return LABEL[a[2]] + tag

    def gt(text, a, b, scale=1.0, key="objective"):  # mean(a) > scale * mean(b)
        d, lo, hi = R.diff(a, b, scale, key)
        what = f"{name(a, b)} - {'' if scale == 1 else f'{scale:g} x '}{name(b, a)} = {d:+.4g} [{lo:+.4g}, {hi:+.4g}]"
        out.append((text, verdict(lo, hi), what + ("" if key == "objective" else f" ({key})")))

    for mv in (1, 10):
        for p in ("fafc", "fafc-0"):
            for base in ("smfu", "fa-avg-flow"):
                gt(f"{LABEL[p]} beats {LABEL[base]} at MaxVar {mv} (Fig. 5.3)", (mv, 0, p), (mv, 0, base))
    gt("closed-loop fAfC beats open-loop fAfC-0 at MaxVar 10 (Fig. 5.4)", (10, 0, "fafc"), (10, 0, "fafc-0"))
    for p, base in (("fafc", "fa-avg-flow"), ("fafc", "fafc-0")):
        leads = {}
        for mv in (1, 10):
            ra, rb = R.runs(mv, 0, p), R.runs(mv, 0, base)
            k = min(len(ra), len(rb))
            leads[mv] = [(ra[i].mean() - rb[i].mean()) / abs(rb[i].mean()) for i in range(k)]
        if all(len(v) for v in leads.values()):
            d, lo, hi = welch(leads[10], leads[1])
            ev = (f"relative lead {np.mean(leads[1]):+.2%} at MaxVar 1, {np.mean(leads[10]):+.2%} at MaxVar 10; "
                  f"growth {d:+.2%} [{lo:+.2%}, {hi:+.2%}]")
        else:
            lo = hi = float("nan")
            ev = "not run"
        out.append((f"{LABEL[p]}'s lead over {LABEL[base]} grows with MaxVar (Fig. 5.3/5.4)", verdict(lo, hi), ev))
    def within(text, a, b, share=0.05):  # |a - b| within ``share`` of b
        d, lo, hi = R.diff(a, b)
        band = share * abs(R.mean(*b))
        v = "HOLDS" if -band < lo and hi < band else "does not hold" if hi < -band or lo > band else "not shown"
        return text, v if np.isfinite(lo) else "not run", \
            f"{LABEL[a[2]]} - {LABEL[b[2]]} = {d:+.4g} [{lo:+.4g}, {hi:+.4g}], {share:.0%} = {band:.4g}"

    def below(text, a, b, scale, key="objective"):  # mean(a) < scale * mean(b)
        d, lo, hi = R.diff(a, b, scale, key)
        out.append((text, verdict(-hi, -lo), f"{name(a, b)} - {scale:.3g} x {name(b, a)} = {d:+.4g} "
                                           f"[{lo:+.4g}, {hi:+.4g}]" + ("" if key == "objective" else f" ({key})")))

    for p in ("ga", "ra"):
        out.append(within(f"{LABEL[p]} converges like fAfC (within 5%, §5.6.1)", (1, 0, p), (1, 0, "fafc")))
    for p in ("ac", "fac"):
        below(f"{LABEL[p]} falls short of 95% of fAfC at 8000 taxis (§5.6.1)", (1, 0, p), (1, 0, "fafc"), 0.95)
    for w in (0, 1):
        learners = ["fafc", "fafc-0", "fa-avg-flow", "ac", "mcac", "ccac", "smfu", "ga", "ra", "fac"] if w == 0 \
            else ["mcac", "ccac", "fafc-g", "vanilla-ac", "fafc", "ac"]
        worst = [R.diff((1, w, "oaa"), (1, w, p)) for p in learners]
        complete = all(np.isfinite(x[1]) for x in worst)  # a learner not run yet: not decided
        lo = min(x[1] for x in worst) if complete else float("nan")
        hi = min(x[2] for x in worst) if complete else float("nan")
        out.append((f"OAA is the best policy at w = {w} (every learner below it, §6.4.1)", verdict(lo, hi),
                    f"smallest OAA - learner lower bound {lo:+.4g}"))
    ratio_claims = [("mcac", 0, 0.85, 89), ("ccac", 0, 0.85, 89), ("mcac", 1, 0.75, 81), ("ccac", 1, 0.75, 81)]
    for p, w, r, thesis in ratio_claims:
        gt(f"{LABEL[p]} reaches {r:.0%} of OAA at w = {w} (thesis ~{thesis}%)", (1, w, p), (1, w, "oaa"), r)
    out.append(within("MCAC ~ CCAC with the QoS reward (within 5%, Fig. 6.2)", (1, 1, "mcac"), (1, 1, "ccac")))
    for p in ("mcac", "ccac"):
        gt(f"{LABEL[p]} beats fAfC-g (fAfC on the global reward) at w = 1 (Fig. 6.3a)", (1, 1, p), (1, 1, "fafc-g"))
    for p in ("mcac", "ccac"):
        gt(f"vanilla AC falls short of {LABEL[p]} at w = 1 ('does not learn any useful policy', Fig. 6.2)",
           (1, 1, p), (1, 1, "vanilla-ac"))
    for p in ("mcac", "ccac"):
        below(f"{LABEL[p]}: w 0 -> 1 cuts the QoS shortfall by >= 15% (thesis 32%)", (1, 1, p), (1, 0, p), 0.85,
              "qos_shortfall")
        gt(f"{LABEL[p]}: w 0 -> 1 keeps >= 95% of the profit (Fig. 6.3b)", (1, 1, p), (1, 0, p), 0.95, key="profit")
        gt(f"{LABEL[p]}: w 1 -> 10 costs profit (Fig. 6.3b)", (1, 1, p), (1, 10, p), key="profit")
    below("MCAC leaves less QoS shortfall than fAfC-g at w = 1 (Fig. 6.3c: fAfC 'fails to achieve such a "
          "balance')", (1, 1, "mcac"), (1, 1, "fafc-g"), 1.0, "qos_shortfall")
    n_claims = len(out)
    # Sanity rows: the same claims with stay in place of the learner; stay must fail each.
    for _p, w, r, _t in ratio_claims[::2]:
        gt(f"stay reaches {r:.0%} of OAA at w = {w}", (1, w, "stay"), (1, w, "oaa"), r)
    out.append(within("stay converges like fAfC (within 5%)", (1, 0, "stay"), (1, 0, "fafc")))
    gt("stay beats fA+avg-flow at MaxVar 1", (1, 0, "stay"), (1, 0, "fa-avg-flow"))
    return out[:n_claims], out[n_claims:]


# ---------------------------------------------------------------------------- report
ROWS_W0 = FIXED + ["smfu", "fa-avg-flow", "fafc-0", "fafc", "ac", "mcac", "ccac", "ga", "ra", "fac"]
ROWS_W = FIXED + ["fafc", "ac", "fafc-g", "vanilla-ac", "mcac", "ccac"]


def table(R: Results, mv, w, rows) -> list[str]:
    lines = ["| policy | seeds | objective (95% CI over seeds) | profit | served rate | QoS shortfall | tuned on dev | iterations |",
             "|---|---|---|---|---|---|---|---|"]
    for p in rows:
        runs = policy_runs(R.cells, mv, w, p, R.seeds)
        if not runs:
            continue
        per = [np.mean(r["objective"]) for r in runs]
        m, h = mean_ci(per) if len(per) > 1 else mean_ci(runs[0]["objective"])
        cols = [np.mean([np.mean(r[k]) for r in runs]) for k in ("profit", "served_rate", "qos_shortfall")]
        hp = runs[0].get("hp")
        hp = ", ".join(f"{k}={v:g}" for k, v in hp.items() if k != "lr_critic") if hp else "-"
        it = "/".join(str(r["iterations"]) for r in runs) if "iterations" in runs[0] else "-"
        note = "" if len(per) > 1 else " (episodes)"
        lines.append(f"| {LABEL[p]} | {len(runs)} | {m:.4g} ± {h:.2g}{note} | {cols[0]:.4g} | {cols[1]:.3f} | "
                     f"{cols[2]:.4g} | {hp} | {it} |")
    return lines


def figures(R: Results, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for p in SWEEP + ["stay", "min-cost-flow"]:
        xs, ms, lo, hi = [], [], [], []
        for mv in MAXVARS:
            per = [r.mean() for r in R.runs(mv, 0, p)]
            if per:
                xs.append(mv), ms.append(np.mean(per)), lo.append(min(per)), hi.append(max(per))
        if xs:
            ax.plot(xs, ms, "o-" if p in SWEEP else "--", label=LABEL[p])
            ax.fill_between(xs, lo, hi, alpha=0.2)
    ax.set_xlabel("MaxVar (demand noise)")
    ax.set_ylabel("objective per episode")
    ax.set_title("thesis81: the MaxVar sweep (Fig. 5.3/5.4); band = range over seeds")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out_dir / "thesis81_maxvar.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (w, names) in zip(axes, ((0, LOCAL + ["mcac", "ccac"]), (1, GLOBAL))):
        for p in names:
            runs = policy_runs(R.cells, 1, w, p if not (p == "fafc-g" and w == 0) else "fafc", R.seeds)
            curves = [np.asarray(r["curve"], float) for r in runs if r.get("curve") and not r.get("source")]
            if not curves:
                continue
            k = 5  # a running mean over the last k iterations (each iteration's objective is a 16-episode sample)
            curves = [np.column_stack([c[k - 1:, 0], np.convolve(c[:, 1], np.ones(k) / k, mode="valid")])
                      for c in curves if len(c) >= k]
            if not curves:
                continue
            grid = np.linspace(max(c[0, 0] for c in curves), min(c[-1, 0] for c in curves), 60)
            ys = np.stack([np.interp(grid, c[:, 0], c[:, 1]) for c in curves])
            line, = ax.plot(grid / 60, ys.mean(0), label=LABEL[p])
            ax.fill_between(grid / 60, ys.min(0), ys.max(0), alpha=0.15, color=line.get_color())
        for rule in ("stay", "oaa"):
            m = R.mean(1, w, rule)
            if np.isfinite(m):
                ax.axhline(m, ls=":", color="grey")
                ax.annotate(LABEL[rule], (0, m), fontsize=7, color="grey")
        ax.set_xlabel("training CPU minutes")
        ax.set_ylabel("objective of the sampled episodes")
        ax.set_title(f"thesis81, MaxVar 1, w = {w}")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    paths.append(out_dir / "thesis81_curves.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def render(R: Results, claim_rows, sanity, last: str, args) -> str:
    stay, oaa = R.mean(1, 0, "stay"), R.mean(1, 0, "oaa")
    served = R.mean(1, 0, "stay", "served_rate")
    lines = ["# thesis81: collective RL against the baselines (thesis §5.6.1, §6.4.1)", "",
             f"Regenerate with `python benchmarks/thesis_table.py --minutes {args.minutes:g} --seeds {args.seeds} "
             f"--sweep-seeds {args.sweep_seeds}` (cells cached in `results/thesis81_cells/`; see the script's "
             "docstring for the phases). Every learner trains "
             f"{args.minutes:g} CPU minutes, one thread; its step size was chosen on scenarios/thesis81-dev from "
             "two candidates (the same search for every learner). Learners start near \"stay\" "
             "(`init_noop_logit`), except rA, which starts uniform. Objective = revenue - move cost - QoS "
             "penalty per episode; QoS shortfall = sum over the 15 QoS zones of max(0, 0.95 d - nhat). "
             "The objective's ± is the 95% t-interval over training seeds (over episodes where one run).", "",
             f"Regime (MaxVar 1, w = 0): stay serves {served:.1%} of the requests (target <= 75%); "
             f"OAA - stay = {(oaa - stay) / abs(oaa):.1%} of OAA's objective (target >= 25%).", ""]
    for mv in MAXVARS:
        lines += [f"## MaxVar {mv}, w = 0", ""] + table(R, mv, 0, ROWS_W0) + [""]
    for w in WEIGHTS[1:]:
        lines += [f"## MaxVar 1, w = {w}", ""] + table(R, 1, w, ROWS_W) + [""]
    lines += ["## Figures", "", "![MaxVar sweep](thesis81_maxvar.png)", "", "![learning curves](thesis81_curves.png)", "",
              "## The thesis's claims", "",
              "Each decided by the 95% interval of a difference (paired by episode against a rule, Welch "
              "over training seeds between learners): HOLDS above zero, does not hold below, not shown across.", ""]
    lines += [f"- {v}: {text} — {why}" for text, v, why in claim_rows]
    lines += ["", "## Sanity rows (stay put through the claims it must fail)", ""]
    lines += [f"- {v}: {text} — {why}" for text, v, why in sanity]
    lines += ["", last, ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="CPU minutes per training run (default 2)")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds of the SEEDED learners (default 3)")
    ap.add_argument("--sweep-seeds", type=int, default=1, help="training seeds at MaxVar 3, 5, 7 (default 1)")
    ap.add_argument("--chunks", type=int, default=3, help="evaluation chunks of 16 episodes (default 3; OAA 1)")
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--cells", default=str(ROOT / "results/thesis81_cells"))
    ap.add_argument("--out", default=str(ROOT / "results/thesis81.md"))
    ap.add_argument("--only", type=int, choices=(1, 2, 3), default=None, help="run only this wave and stop")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: write the table from the cells there are (the others: 'not run')")
    add_parallel_args(ap)
    args = ap.parse_args()
    cells = Path(args.cells)
    cells.mkdir(parents=True, exist_ok=True)
    for k, wave in enumerate(plan(args), 1):
        if args.report_only or args.only not in (None, k):
            continue
        todo = [(cells, c, args) for c in wave if not (cells / f"{c.key}.json").exists()]
        for _ in map_jobs(run_cell, todo, workers=args.workers, address=args.address, label=f"wave {k}"):
            pass
    if args.only:
        return
    R = Results(cells, args.seeds)
    claim_rows, sanity = claims(R)
    held = sum(v == "HOLDS" for _, v, _ in claim_rows)
    unshown = sum(v == "not shown" for _, v, _ in claim_rows)
    stay_passes = sum(v == "HOLDS" for _, v, _ in sanity)
    ratio = max(R.mean(1, 0, "mcac"), R.mean(1, 0, "ccac")) / R.mean(1, 0, "oaa")
    not_run = sum(v == "not run" for _, v, _ in claim_rows)
    last = (f"thesis_claims_held={held}/{len(claim_rows)} claims_not_shown={unshown} stay_passes={stay_passes} "
            f"mcac_vs_oaa={ratio:.3f}" + (f" claims_not_run={not_run}" if not_run else ""))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    figures(R, out.parent)
    text = render(R, claim_rows, sanity, last, args)
    write_text(out, text)
    print(text)


if __name__ == "__main__":
    main()
