"""The thesis's claims on its other domains: police patrolling, robot patrolling, grid navigation.

Domains (``cdec_sumo.domains``, built from ``scenarios/police`` and the grid scenario files by
``make_domain``): ``police`` (§6.4.2: 24 sectors, 16 cars, one 7-19 h shift of 5-min periods;
learners and the static MIP allocation start from that allocation), ``patrol:N[:L]`` (§6.4.3,
Fig. 6.5: an L x L grid, default 4, N robots, 40 periods; N = 2, 4, 8 and a 6 x 6 grid with 4)
and ``navigation:N`` (§5.6.2, Fig. 5.5-5.7: a 5 x 5 grid, N = 1, 5, 10, 20 robots, 50 periods). Every learner trains ``--minutes`` CPU minutes per training seed
(``--seeds``, default hyper-parameters but the actor's step, ``--lr``, the same for all), then
each policy is evaluated on ``--episodes`` episodes of one evaluation seed (the same draws of d
for every policy where d does not depend on the agents).

Each claim compares two policies by the difference of their mean objective (per episode) with
a 95% Welch t-interval over training seeds (a rule has one "seed": its episodes' mean, paired
to each learner seed's on the same episodes where the claim says so). "holds": the interval
is above 0 (below, for "fewer late"); "fails": entirely on the other side; "not shown": it
covers 0. Stay (the sanity floor) is printed beside every domain.

    python benchmarks/thesis_domains.py [--minutes 1] [--seeds 0 1 2] [--episodes 32] [--workers 2]

Writes ``results/thesis_domains.md``; last line ``domain_claims_held=<k>/<n>``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cdec_sumo.outputs import write_text  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402
from cdec_sumo.stats import welch  # noqa: E402

POLICE_LEARNERS = ("mcac", "ccac", "vanilla-ac")
PATROL = {"specs": ("patrol:2", "patrol:4", "patrol:8", "patrol:4:6"), "learners": ("mcac", "ccac", "vanilla-ac")}
NAVIGATION = {"ns": (1, 5, 10, 20), "learners": ("fafc", "fafc-0", "fa-avg-flow", "fac")}
POLICE_BATCH = 2  # episodes per iteration: a shift of 144 periods and 504 states is heavy (the thesis: one day)


def make(spec: str):
    """The domain of ``spec`` (``police``, ``patrol:N[:L]``, ``navigation:N``): the scenario
    file's, with the spec's sizes."""
    import dataclasses

    from cdec_sumo.domains import make_domain
    from cdec_sumo.scenario import load_scenario

    kind, _, rest = spec.partition(":")
    if kind == "police":
        from cdec_sumo.domains.police import static_allocation

        dom = make_domain(load_scenario(ROOT / "scenarios/police"))
        return dom.with_allocation(static_allocation(dom))
    n, _, size = rest.partition(":")
    if kind in ("patrol", "navigation"):
        name = "grid_patrol" if kind == "patrol" else "grid_navigation"
        scen = load_scenario(ROOT / "scenarios" / name)
        params = {"size": int(size or (4 if kind == "patrol" else 5)), "agents": int(n),
                  "horizon": 40 if kind == "patrol" else 50}
        return make_domain(dataclasses.replace(scen, params={**scen.params, **params}))
    raise ValueError(f"unknown domain spec {spec!r}")


def job(spec: str, policy: str, seed: int, minutes: float, lr: float, episodes: int) -> dict:
    """Train ``policy`` (a learner) for ``minutes`` CPU minutes, or take the rule; evaluate it."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.policies import HEURISTICS
    from cdec_sumo.sampler import sample_episodes

    dom = make(spec)
    row = {"spec": spec, "policy": policy, "seed": seed}
    if policy in HEURISTICS:
        pol = HEURISTICS[policy]()
    else:
        from cdec_sumo.learn.algorithms import make_learner
        from cdec_sumo.learn.hparams import HyperParams
        from cdec_sumo.learn.loop import run

        hp = HyperParams(lr_actor=lr, batch=POLICE_BATCH) if spec == "police" else HyperParams(lr_actor=lr)
        learner = make_learner(policy, dom, hp, seed)
        t0 = time.process_time()
        for _ in run(learner, minutes=minutes, clock="cpu"):
            pass
        row.update(iterations=learner.iteration, cpu_s=time.process_time() - t0)
        pol = learner.as_policy()
    ro = sample_episodes(dom, pol, episodes, np.random.default_rng(12345), transitions=False)
    row["objective"] = ro.reward.sum(1).tolist()
    if spec == "police":
        row["incidents"] = ro.demand[..., 0].sum(1).tolist()
    return row


def verdict(lo: float, hi: float, sign: int = 1) -> str:
    lo, hi = (lo, hi) if sign > 0 else (-hi, -lo)
    return "holds" if lo > 0 else "fails" if hi < 0 else "not shown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=1.0, help="CPU minutes per learner and seed (grid domains)")
    ap.add_argument("--police-minutes", type=float, default=2.0, help="CPU minutes per learner and seed on police")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3, help="actor step of every learner")
    ap.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / "_cache" / "thesis_domains")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "thesis_domains.md")
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    if len(args.seeds) < 2 or args.minutes <= 0 or args.episodes < 2:
        ap.error("need at least 2 seeds, --minutes > 0 and --episodes >= 2")
    specs = {"police": ("stay", "uniform") + POLICE_LEARNERS}
    specs.update({s: ("stay", "uniform") + PATROL["learners"] for s in PATROL["specs"]})
    specs.update({f"navigation:{n}": ("stay", "uniform") + NAVIGATION["learners"] for n in NAVIGATION["ns"]})
    jobs = [(s, p, seed, args.police_minutes if s == "police" else args.minutes, args.lr, args.episodes)
            for s, pols in specs.items() for p in pols for seed in ([0] if p in ("stay", "uniform") else args.seeds)]
    rows = run_jobs(job, jobs, args.cache, workers=args.workers, address=args.address, label="train + evaluate",
                    name=lambda j: f"{j[0].replace(':', '')}-{j[1]}-s{j[2]}-{j[3]:g}min-lr{j[4]:g}-{j[5]}",
                    describe=lambda r: f"objective {np.mean(r['objective']):.2f}")
    res: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        res.setdefault((r["spec"], r["policy"]), []).append(r)

    def means(spec, pol, key="objective"):
        return [float(np.mean(r[key])) for r in res[(spec, pol)]]

    def late_share(spec, pol):
        return [float(-np.sum(r["objective"]) / np.sum(r["incidents"])) for r in res[(spec, pol)]]

    lines = [f"# python benchmarks/thesis_domains.py --minutes {args.minutes:g} --police-minutes {args.police_minutes:g} "
             f"--seeds {' '.join(map(str, args.seeds))} --episodes {args.episodes} --lr {args.lr:g}", "",
             f"Learners {args.minutes:g} CPU min per seed ({args.police_minutes:g} on police, {POLICE_BATCH} episodes per iteration), seeds {' '.join(map(str, args.seeds))}; {args.episodes} "
             "evaluation episodes; mean objective per episode ± 95% t-interval over seeds (rules: over episodes).", ""]

    def say(text=""):
        print(text, flush=True)
        lines.append(text)

    from cdec_sumo.stats import mean_ci

    width = max(map(len, specs.values()))
    say("| domain | " + " | ".join(["stay", "uniform"] + [f"learner {k}" for k in range(1, width - 1)]) + " |")
    say("|---" * (width + 1) + "|")
    for spec, pols in specs.items():
        cells = []
        for p in pols:
            vals = means(spec, p) if p not in ("stay", "uniform") else res[(spec, p)][0]["objective"]
            m, h = mean_ci(vals)
            cells.append(f"{p} {m:.2f} ± {h:.2f}")
        say(f"| {spec} | " + " | ".join(cells + [""] * (width - len(cells))) + " |")
    say()
    say("Police: share of incidents reached late (mean over seeds): " + ", ".join(
        f"{p} {np.mean(late_share('police', p)):.2%}" for p in specs["police"]) + " (stay = the static MIP allocation)")
    say()

    claims = []

    def claim(text, a, b, sign=1):
        d, lo, hi = welch(a, b)
        v = verdict(lo, hi, sign)
        claims.append(v)
        say(f"- {text}: {d:+.3f} ({lo:+.3f}, {hi:+.3f}) -> **{v}**")

    say("Claims (difference, 95% Welch interval over seeds):")
    claim("police: MCAC > CCAC (objective)", means("police", "mcac"), means("police", "ccac"))
    claim("police: MCAC's late share < the static MIP allocation's", late_share("police", "mcac"),
          late_share("police", "stay"), sign=-1)
    claim("police: MCAC > vanilla AC", means("police", "mcac"), means("police", "vanilla-ac"))
    for s in PATROL["specs"]:
        _, n, size = (s.split(":") + ["4"])[:3]
        what = f"patrol N={n}" + (f" on {size}x{size}" if size != "4" else "")
        claim(f"{what}: MCAC > CCAC (Fig. 6.5: CCAC suffers where n_sa is sparse)", means(s, "mcac"), means(s, "ccac"))
        claim(f"{what}: MCAC > vanilla AC", means(s, "mcac"), means(s, "vanilla-ac"))
        claim(f"{what}: MCAC > stay (sanity)", means(s, "mcac"), res[(s, "stay")][0]["objective"])
    big = f"navigation:{max(NAVIGATION['ns'])}"
    claim(f"navigation N={max(NAVIGATION['ns'])}: fAfC (closed loop) > fAfC-0 (open loop)",
          means(big, "fafc"), means(big, "fafc-0"))
    claim(f"navigation N={max(NAVIGATION['ns'])}: fAfC-0 > fA+avg-flow", means(big, "fafc-0"), means(big, "fa-avg-flow"))
    small = f"navigation:{min(NAVIGATION['ns'])}"
    gap = {s: np.subtract(means(s, "fafc"), means(s, "fafc-0")) for s in (small, big)}  # paired by seed
    claim(f"navigation: fAfC's lead over fAfC-0 grows from N={min(NAVIGATION['ns'])} to N={max(NAVIGATION['ns'])}",
          gap[big], gap[small])
    claim(f"navigation N={max(NAVIGATION['ns'])}: fAfC > fAC", means(big, "fafc"), means(big, "fac"))
    gap = {s: np.subtract(means(s, "fafc"), means(s, "fac")) for s in (small, big)}
    claim(f"navigation: fAC falls further behind fAfC from N={min(NAVIGATION['ns'])} to N={max(NAVIGATION['ns'])} "
          "(Fig. 5.5-5.7: fAC gets worse as the population grows)", gap[big], gap[small])
    say()
    held = sum(c == "holds" for c in claims)
    say(f"domain_claims_held={held}/{len(claims)} not_shown={sum(c == 'not shown' for c in claims)}")
    write_text(args.out, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
