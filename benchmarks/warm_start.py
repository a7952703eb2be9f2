"""Is it the learner or where it starts? Learners started from min-cost-flow's own moves, in the
calibrated count model.

On grid9 every learner trained on the calibrated model stays below min-cost-flow in that model
itself, on its own objective too (results/calibration_grid9.txt), and more training does not
close the gap (README). This asks whether a better start would: for each of ``--algos``, one
learner trained ``--minutes`` CPU minutes from the usual start (near "stay"), and one whose
policy network first imitates min-cost-flow (behaviour cloning: the cross-entropy of the network
against the planner's moves, ``sum n_sa[i, j] log pi(j | i, o)`` over ``--clone-batches`` batches
of the planner's episodes, ``--clone-steps`` Adam steps), whose critic then learns the cloned
policy's values for ``--critic-warmup`` iterations with the actor held still (a fresh critic's
first gradients would otherwise undo the start), and which then trains as the other does, with
the actor's learning rate times ``--lr-scale``. Every policy is evaluated on the same
``--episodes`` episodes of the calibrated model (demand seed ``--eval-seed``): served passengers
and the objective the learners maximise, means with 95% t-intervals; stay, the sanity baseline,
must fall below both rules. The cloned policy loses a little to the planner it copies by
construction: each taxi draws its own move from the shares the planner gives its zone.

The calibration is fidelity.py's (fitted again from its cached runs, as calibration_payoff.py
does; ``--cache``). Each trained learner is saved as ``cache/<scenario>/warm-<algo>-<start>[-<hp>].pt``
(its result kept in ``cache/<scenario>/warm-learners``, named by the calibration file's digest,
so a refitted model trains them again), then stay, the planner and every learner run in SUMO
(the bridge, ``--sumo-seeds``, none: no SUMO run; kept in ``cache/<scenario>/warm-runs``, a
learner's by its checkpoint's digest): served per seed, means with 95% t-intervals over the
seeds and the difference to the planner paired by seed.

    python benchmarks/warm_start.py [--scenario grid9] [--algos fafc mcac ccac] [--minutes 4]
                                    [--hp lr_actor=3e-3 ...] [--sumo-seeds 2 3 4] [--workers 2]
                                    [--cache benchmarks/_cache/fidelity]

Last line: ``scenario=<s> planner=<a> cloned=<b> tuned_best=<c> scratch_best=<d>`` (mean served
in the calibrated model: min-cost-flow, its clone, the best cloned-then-trained learner, the best
learner trained from the usual start), then, with SUMO seeds, ``sumo_best=<e> sumo_planner=<f>
sumo_wins=<k>/<n>`` (the best learner's mean served in SUMO, the planner's, and in how many seeds
that learner serves more than the planner).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.parallel import add_parallel_args, run_jobs  # noqa: E402
from cdec_sumo.scenario import file_digest, load_scenario  # noqa: E402
from cdec_sumo.stats import mean_ci  # noqa: E402

PLANNER = "min-cost-flow"


def calibrated_domain(scenario: str):
    """The taxi domain of a calibrated scenario file (calibration_payoff.calibrated_scenario's)."""
    from cdec_sumo.domains import make_domain

    scen = load_scenario(scenario)
    return scen, make_domain(scen)


def evaluate(domain, policy, episodes: int, seed: int, batch: int = 48) -> dict:
    """Served passengers and objective per episode of ``policy`` in ``domain``, on the demand and
    initial counts that ``seed`` draws (the same for every policy: differences are paired)."""
    from cdec_sumo.sampler import sample_episodes
    from cdec_sumo.simulate import episode_totals, kpi_table

    draw = np.random.default_rng(seed)
    demand = domain.sample_global(draw, episodes)
    n_s0 = domain.initial_counts(draw, episodes)
    rng = np.random.default_rng(seed + 1)
    served, objective = [], []
    for lo in range(0, episodes, batch):
        hi = min(lo + batch, episodes)
        ro = sample_episodes(domain, policy, hi - lo, rng, demand=demand[lo:hi].copy(), n_s0=n_s0[lo:hi],
                             transitions=False)
        tot = episode_totals(kpi_table(domain, ro))
        served += tot["served"].tolist()
        objective += tot["objective"].tolist()
    return {"served": served, "objective": objective}


def summary(ev: dict, base: dict | None = None) -> str:
    """Means with 95% t-halfwidths; with ``base``, also the mean paired difference to it."""
    out = []
    for k in ("served", "objective"):
        m, h = mean_ci(np.asarray(ev[k], float))
        out.append(f"{m:>10.1f} ±{h:>5.1f}")
        if base is not None:
            dm, dh = mean_ci(np.asarray(ev[k], float) - np.asarray(base[k], float))
            out.append(f"{dm:>+8.1f} ±{dh:>4.1f}")
        else:
            out.append(f"{'':>15}")
    return "".join(out)


def clone(learner, domain, planner, batches: int, steps: int, seed: int) -> float:
    """Fit ``learner.policy`` to the planner's moves on ``batches`` batches of its episodes:
    Adam on ``-sum n_sa log pi / sum n_sa``. Returns the last loss (nats per taxi)."""
    import torch

    from cdec_sumo.learn.loop import Batch
    from cdec_sumo.sampler import sample_episodes

    rng = np.random.default_rng(seed)
    data = []
    for _ in range(batches):
        b = Batch(domain, sample_episodes(domain, planner, learner.hp.batch, rng, transitions=False))
        data.append((b.obs, b.t, b.n_sa))
    opt = torch.optim.Adam(learner.policy.parameters(), lr=1e-2)
    loss = torch.tensor(float("nan"))
    for step in range(steps):
        obs, t, n_sa = data[step % len(data)]
        loss = -(n_sa * learner.policy(obs, t).clamp(min=-30.0)).sum() / n_sa.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(loss.detach())


def one_learner(scenario: str, algo: str, start: str, minutes: float, seed: int, clone_batches: int,
                clone_steps: int, critic_warmup: int, lr_scale: float, episodes: int, eval_seed: int,
                hp_items: list[str], save: str) -> dict:
    """Train ``algo`` from ``start`` ("usual" or "cloned") on the calibrated scenario (hyper-parameters:
    the scenario's, then ``hp_items``, ``KEY=VALUE``), evaluate it and save it to ``save``."""
    import torch

    from cdec_sumo.learn.algorithms import make_learner
    from cdec_sumo.learn.checkpoint import save_checkpoint
    from cdec_sumo.learn.hparams import from_scenario, parse_assignments
    from cdec_sumo.learn.loop import run
    from cdec_sumo.planners import make_planner

    torch.set_num_threads(1)
    scen, domain = calibrated_domain(scenario)
    hp = from_scenario(scen, parse_assignments(hp_items))
    learner = make_learner(algo, domain, hp, seed)
    row = dict(algo=algo, start=start)
    cpu0 = time.process_time()
    if start == "cloned":
        row["clone_loss"] = clone(learner, domain, make_planner(PLANNER, domain), clone_batches, clone_steps, seed)
        row["cloned"] = evaluate(domain, learner.as_policy(), episodes, eval_seed)
        if learner.critic is not None:
            for g in learner.actor_opt.param_groups:
                g["lr"] = 0.0
            for _ in run(learner, iters=critic_warmup):
                pass
        for g in learner.actor_opt.param_groups:
            g["lr"] = hp.lr_actor * lr_scale
        row["start_cpu_s"] = time.process_time() - cpu0
        learner.iteration = 0
    iters = 0
    for m in run(learner, minutes=minutes, clock="cpu"):
        iters = m["iteration"]
    row["iterations"] = iters
    row["trained"] = evaluate(domain, learner.as_policy(), episodes, eval_seed)
    save_checkpoint(save, learner, scen)
    return row


def in_sumo(name: str, cal_toml: Path, ckpts: list[str], rows: list[dict], args, cache: Path) -> str:
    """stay, the planner and every trained learner in SUMO on ``args.sumo_seeds`` (the calibrated
    scenario, bridge runs kept in ``cache/<name>/warm-runs``, a learner's named by its checkpoint's
    digest); prints served per seed, means with 95% t-intervals and the difference to the planner
    paired by seed; returns the last line's SUMO part."""
    import sumo_validate
    from cdec_sumo.sumo.calibrate import checkpoint_tag

    labels = {"stay": "stay", PLANNER: PLANNER}
    labels.update({ck: f"{r['algo']}: {'usual start' if r['start'] == 'usual' else 'cloned, then trained'}"
                   for ck, r in zip(ckpts, rows)})
    jobs = [(str(cal_toml), seed, Path(spec).stem if spec.endswith(".pt") else spec, spec, 2, False, None)
            for seed in args.sumo_seeds for spec in labels]
    runs = run_jobs(sumo_validate.run_one, jobs, cache / name / "warm-runs", workers=args.workers,
                    address=args.address, label="SUMO runs",
                    name=lambda job: sumo_validate.run_name(job) + checkpoint_tag(job[3]),
                    describe=lambda r: f"served {r['served']:.0f}, status {r['status']}")
    served = {spec: np.array([r["served"] for r, job in zip(runs, jobs) if job[3] == spec], float) for spec in labels}
    broken = [f"{job[2]} seed {job[1]}: {r['status']}" for r, job in zip(runs, jobs) if r["status"] != "ok"]
    seeds = " ".join(f"{f'seed {s}':>9}" for s in args.sumo_seeds)
    print(f"served passengers in SUMO ({name}, bridge, seeds {' '.join(map(str, args.sumo_seeds))}; "
          f"vs {PLANNER}: paired by seed)")
    print(f"{'policy':<34}{seeds}{'mean':>10} {'95% CI':>7}{'vs ' + PLANNER[:5]:>17}")
    plan = served[PLANNER]
    for spec, label in labels.items():
        v = served[spec]
        m, h = mean_ci(v)
        diff = "" if spec == PLANNER else "{:>+9.1f} ±{:>6.1f}".format(*mean_ci(v - plan))
        print(f"{label:<34}{''.join(f'{x:>9.0f}' for x in v)}{m:>10.1f} ±{h:>6.1f}{diff}")
    for line in broken:
        print(f"did not finish: {line} (its served passengers count its finished periods only)")
    top = max(ckpts, key=lambda ck: served[ck].mean())
    wins = int((served[top] > plan).sum())
    print(f"best learner in SUMO: {labels[top]} ({served[top].mean():.1f}); it serves more than {PLANNER} "
          f"in {wins}/{len(plan)} seeds")
    return f"sumo_best={served[top].mean():.1f} sumo_planner={plan.mean():.1f} sumo_wins={wins}/{len(plan)}"


def main(argv=None) -> int:
    import calibration_payoff

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="grid9", help="scenario folder under scenarios/")
    ap.add_argument("--algos", nargs="+", default=["fafc", "mcac", "ccac"])
    ap.add_argument("--minutes", type=float, default=4.0, help="CPU minutes of training per learner (default 4)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--clone-batches", type=int, default=8)
    ap.add_argument("--clone-steps", type=int, default=1500)
    ap.add_argument("--critic-warmup", type=int, default=300)
    ap.add_argument("--lr-scale", type=float, default=0.3)
    ap.add_argument("--hp", nargs="*", default=[], metavar="KEY=VALUE",
                    help="hyper-parameters over the scenario's [learning] (as train's --hp), for every learner")
    ap.add_argument("--episodes", type=int, default=192)
    ap.add_argument("--eval-seed", type=int, default=123)
    ap.add_argument("--sumo-seeds", type=int, nargs="*", default=[2, 3, 4],
                    help="SUMO seeds (not the fit seeds) to run stay, the planner and every trained learner on "
                         "(none: no SUMO run)")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"))
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    if set(args.sumo_seeds) & set(args.fit_seeds):
        ap.error("--sumo-seeds must differ from --fit-seeds")
    from cdec_sumo.planners import make_planner
    from cdec_sumo.registry import make_policy

    name, cache = args.scenario, Path(args.cache)
    scen = load_scenario(ROOT / "scenarios" / name)
    cal_toml = calibration_payoff.calibrated_scenario(name, scen, args, cache)
    _, domain = calibrated_domain(cal_toml)
    rules = {p: evaluate(domain, make_policy(p, scen, domain) if p == "stay" else make_planner(p, domain),
                         args.episodes, args.eval_seed) for p in ("stay", PLANNER)}
    jobs = [(str(cal_toml), algo, start, args.minutes, args.seed, args.clone_batches, args.clone_steps,
             args.critic_warmup, args.lr_scale, args.episodes, args.eval_seed, list(args.hp),
             str(cache / name / f"warm-{algo}-{start}{'-' + '-'.join(args.hp) if args.hp else ''}.pt"))
            for algo in args.algos for start in ("usual", "cloned")]
    fit = file_digest(cache / name / "calibration.toml")[:10]  # a learner's result is its calibration's
    kept = cache / name / "warm-learners"

    def learner_name(job: tuple) -> str:
        return (f"{Path(job[-1]).stem}-{job[3]:g}min-seed{job[4]}-clone{job[5]}x{job[6]}-warm{job[7]}"
                f"-lr{job[8]:g}-eval{job[9]}at{job[10]}-{fit}")

    for job in jobs:  # a kept result whose checkpoint is gone is trained again (SUMO runs the checkpoint)
        if not Path(job[-1]).exists():
            (kept / f"{learner_name(job)}.json").unlink(missing_ok=True)
    rows = run_jobs(one_learner, jobs, kept, workers=args.workers, address=args.address, label="learners",
                    name=learner_name, describe=lambda r: f"served {np.mean(r['trained']['served']):.1f}")

    base = rules[PLANNER]
    print(f"{name}: the calibrated count model ({cal_toml.name}), {args.episodes} episodes (demand seed "
          f"{args.eval_seed}); learners {args.minutes:g} CPU minutes each, training seed {args.seed}"
          f"{', hyper-parameters ' + ' '.join(args.hp) if args.hp else ''}; "
          f"vs {PLANNER}: the mean difference on the same episodes")
    print(f"{'policy':<34}{'served':>10} {'95% CI':>6}{'vs ' + PLANNER[:5]:>15}{'objective':>10} {'95% CI':>6}"
          f"{'vs ' + PLANNER[:5]:>15}")
    for p, ev in rules.items():
        print(f"{p:<34}{summary(ev, None if p == PLANNER else base)}")
    for r in rows:
        if r["start"] == "cloned":
            print(f"{r['algo'] + ': ' + PLANNER + ' cloned':<34}{summary(r['cloned'], base)}  "
                  f"cross-entropy {r['clone_loss']:.3f} nats")
        how = "from the usual start" if r["start"] == "usual" else "cloned, then trained"
        extra = f"{r['iterations']} iterations" + (
            f" (+{r['start_cpu_s']:.0f} CPU s cloning and critic warm-up)" if r["start"] == "cloned" else "")
        print(f"{r['algo'] + ': ' + how:<34}{summary(r['trained'], base)}  {extra}")
    mean = lambda ev: float(np.mean(ev["served"]))  # noqa: E731
    best = lambda start: max(mean(r["trained"]) for r in rows if r["start"] == start)  # noqa: E731
    cloned = max(mean(r["cloned"]) for r in rows if r["start"] == "cloned")
    last = (f"scenario={name} planner={mean(base):.1f} cloned={cloned:.1f} "
            f"tuned_best={best('cloned'):.1f} scratch_best={best('usual'):.1f}")
    if args.sumo_seeds:
        last += " " + in_sumo(name, cal_toml, [job[-1] for job in jobs], rows, args, cache)
    print(last)
    return 0


if __name__ == "__main__":
    sys.exit(main())
