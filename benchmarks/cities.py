"""Every policy on the 13 real cities of RL4AMOD's data, in the count model.

For each city (``scenarios/<city>``, imported by ``scenarios/build.py``): the rules stay (the
sanity floor), greedy, plus-one, min-cost-flow and OAA, and the learners fAfC, MCAC and CCAC
trained on the city's count model for ``--minutes`` CPU minutes each (the same budget for
every learner, default hyper-parameters: nothing is tuned on these cities) with ``--seeds``
training seeds. Every policy is evaluated on the same ``--episodes`` episodes (seed 0: the
same demand draws for every policy, common random numbers).

Per city and policy: served share (served / requests), profit (the objective: fares net of
the peer's operating cost, less empty-driving cost; RL4AMOD's "reward"), and empty
vehicle-hours (the source files have times, not distances, so no km). The learned policies'
gain is the best learner's mean profit (over seeds and episodes) less the best rule's, with
a 95% interval from a two-level bootstrap (training seeds, then episodes, resampled; the
episodes are paired across policies). A learner "beats the best rule" when the interval's
lower end is above 0.

    python benchmarks/cities.py [--cities ...] [--minutes 1] [--seeds 0 1 2] [--episodes 32]
                                [--workers 2] [--cache DIR] [--out results/cities.md]

Last line: ``cities=<n> learned_beats_best_rule=<k>/<n>``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scenarios"))

from build import CITIES  # noqa: E402
from cdec_sumo.outputs import write_text  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, map_jobs, run_jobs  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402

RULES = ("stay", "greedy", "plus-one", "min-cost-flow", "oaa")
LEARNERS = ("fafc", "mcac", "ccac")
BOOTSTRAP = 4000


def train(city: str, algo: str, seed: int, minutes: float, path: str) -> tuple[int, float]:
    """Train ``algo`` on the city's count model for ``minutes`` CPU minutes; save to ``path``."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.domains import make_domain
    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import save_checkpoint
    from cdec_sumo.learn.hparams import from_scenario
    from cdec_sumo.learn.loop import run
    from cdec_sumo.scenario import load_scenario

    scen = load_scenario(ROOT / "scenarios" / city)
    t0 = time.process_time()
    learner = make_learner(algo, make_domain(scen), from_scenario(scen), seed)
    for _ in run(learner, minutes=minutes, clock="cpu"):
        pass
    save_checkpoint(path, learner, scen)
    return learner.iteration, time.process_time() - t0


def evaluate(city: str, policy: str, spec: str, episodes: int) -> dict:
    """Per-episode profit, served, requests and empty vehicle-hours of one policy (episodes of seed 0)."""
    import torch

    torch.set_num_threads(1)
    from cdec_sumo.domains import make_domain
    from cdec_sumo.learn.commands import evaluate_policy
    from cdec_sumo.registry import make_policy
    from cdec_sumo.scenario import load_scenario

    scen = load_scenario(ROOT / "scenarios" / city)
    domain = make_domain(scen)
    # Empty driving: the free-flow time of every move a free taxi makes to another zone (staying drives nowhere).
    moves = domain._free_valid & (domain.slot_zone != domain.zone_of_state[:, None])
    slot_h = np.where(moves, scen.time_s[domain.zone_of_state[:, None], domain.slot_zone], 0.0) / 3600
    empty: list[float] = []
    per_ep = evaluate_policy(domain, make_policy(spec, scen, domain), episodes, 0,
                             on_batch=lambda ro, _: empty.extend((ro.counts.n_sa * slot_h).sum((1, 2, 3))))
    return dict(city=city, policy=policy, profit=per_ep["objective"].tolist(), served=per_ep["served"].tolist(),
                requests=per_ep["requests"].tolist(), empty_h=empty)


def gain_interval(learned: np.ndarray, rule: np.ndarray, rng: np.random.Generator) -> tuple[float, float, float]:
    """(mean gain, 2.5%, 97.5%) of ``learned`` [seeds, episodes] over ``rule`` [episodes]:
    seeds and episodes resampled (episodes paired)."""
    n_s, n_e = learned.shape
    diff = learned - rule[None]
    s = rng.integers(0, n_s, (BOOTSTRAP, n_s))
    e = rng.integers(0, n_e, (BOOTSTRAP, n_e))
    boot = diff[s[:, :, None], e[:, None, :]].mean((1, 2))
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(diff.mean()), float(lo), float(hi)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cities", nargs="+", default=list(CITIES), choices=CITIES, metavar="CITY")
    ap.add_argument("--minutes", type=float, default=1.0, help="CPU minutes of training per learner and seed")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds of each learner")
    ap.add_argument("--episodes", type=int, default=32, help="evaluation episodes per policy")
    ap.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / "_cache" / "cities")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "cities.md")
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    if args.minutes <= 0 or args.episodes < 2 or not args.seeds:
        ap.error("need --minutes > 0, --episodes >= 2 and at least one seed")
    ck = args.cache / "checkpoints"
    ck.mkdir(parents=True, exist_ok=True)
    lines = [f"# python benchmarks/cities.py --minutes {args.minutes:g} --seeds {' '.join(map(str, args.seeds))} "
             f"--episodes {args.episodes}" + (f" --cities {' '.join(args.cities)}" if args.cities != list(CITIES) else ""),
             ""]

    def say(text: str = "") -> None:
        print(text, flush=True)
        lines.append(text)

    def ckpt(city, algo, seed):
        return ck / f"{city}-{algo}-s{seed}-{args.minutes:g}min.pt"

    todo = [(c, a, s, args.minutes, str(ckpt(c, a, s))) for c in args.cities for a in LEARNERS for s in args.seeds
            if not ckpt(c, a, s).exists()]
    print(f"{len(todo)} learners to train ({args.minutes:g} CPU min each)", flush=True)
    for k, (iters, cpu) in map_jobs(train, todo, workers=args.workers, address=args.address, label="train"):
        print(f"{todo[k][0]} {todo[k][1]} seed {todo[k][2]}: {iters} iterations in {cpu:.0f} CPU s", flush=True)

    jobs = [(c, p, p, args.episodes) for c in args.cities for p in RULES]
    jobs += [(c, f"{a}-s{s}", str(ckpt(c, a, s)), args.episodes) for c in args.cities for a in LEARNERS
             for s in args.seeds]
    rows = run_jobs(evaluate, jobs, args.cache / "eval", workers=args.workers, address=args.address,
                    label="evaluations", name=lambda j: f"{j[0]}-{j[1]}-{args.minutes:g}min-{j[3]}",
                    describe=lambda r: f"profit {np.mean(r['profit']):.0f}")
    res = {(r["city"], r["policy"]): r for r in rows}

    def arr(city, policy, key):
        return np.asarray(res[(city, policy)][key], float)

    def learned(city, algo, key="profit"):
        return np.stack([arr(city, f"{algo}-s{s}", key) for s in args.seeds])

    def share(city, policy_rows):
        return float(np.mean([arr(city, p, "served").sum() / arr(city, p, "requests").sum() for p in policy_rows]))

    rng = np.random.default_rng(0)
    say(f"Count model, the peer's window of each city; learners {args.minutes:g} CPU min each, "
        f"seeds {' '.join(map(str, args.seeds))}; {args.episodes} episodes per policy (same demand draws).")
    say("Profit: fares net of the peer's operating cost minus empty-driving cost (its 'reward'); "
        "gain: best learner - best rule, 95% bootstrap interval over seeds and paired episodes.")
    say()
    say("| city | zones | taxis | trips | stay served | best rule | served | profit | empty veh-h "
        "| best learned | served | profit | empty veh-h | gain (95% CI) | beats |")
    say("|---" * 15 + "|")
    wins = 0
    for c in args.cities:
        from cdec_sumo.scenario import load_scenario

        scen = load_scenario(ROOT / "scenarios" / c)
        rule = max(RULES, key=lambda p: arr(c, p, "profit").mean())
        algo = max(LEARNERS, key=lambda a: learned(c, a).mean())
        g, lo, hi = gain_interval(learned(c, algo), arr(c, rule, "profit"), rng)
        beats = lo > 0
        wins += beats
        seeds = [f"{algo}-s{s}" for s in args.seeds]
        say(f"| {c} | {scen.n_zones} | {scen.fleet_size} | {scen.demand_mean.sum():.0f} "
            f"| {share(c, ['stay']):.1%} | {rule} | {share(c, [rule]):.1%} | {arr(c, rule, 'profit').mean():.0f} "
            f"| {arr(c, rule, 'empty_h').mean():.0f} | {algo} | {share(c, seeds):.1%} | {learned(c, algo).mean():.0f} "
            f"| {learned(c, algo, 'empty_h').mean():.0f} | {g:+.0f} ({lo:+.0f}, {hi:+.0f}) "
            f"| {'yes' if beats else 'no'} |")
    say()
    say("Profit per policy (mean ± 95% t-interval over episodes; learners: over seeds x episodes):")
    say()
    names = list(RULES) + list(LEARNERS)
    say("| city | " + " | ".join(names) + " |")
    say("|---" * (len(names) + 1) + "|")
    for c in args.cities:
        cells = ["{:.0f} ± {:.0f}".format(*mean_ci(arr(c, p, "profit"))) for p in RULES]
        cells += ["{:.0f} ± {:.0f}".format(*mean_ci(learned(c, a).mean(1))) for a in LEARNERS]
        say(f"| {c} | " + " | ".join(cells) + " |")
    say("(learners' ± is over training seeds' means)")
    say()
    say("Served share per policy:")
    say()
    say("| city | " + " | ".join(names) + " |")
    say("|---" * (len(names) + 1) + "|")
    for c in args.cities:
        cells = [f"{share(c, [p]):.1%}" for p in RULES] + [f"{share(c, [f'{a}-s{s}' for s in args.seeds]):.1%}"
                                                          for a in LEARNERS]
        say(f"| {c} | " + " | ".join(cells) + " |")
    say()
    say(f"cities={len(args.cities)} learned_beats_best_rule={wins}/{len(args.cities)}")
    write_text(args.out, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
