"""On-policy rounds on a stranger city: does fitting again on the learner's own SUMO runs close the gap?

A learner maximises the calibrated model, so it goes where the model over-predicts. The
on-policy round (README, step 7 of the path to a validated policy) runs the learned policy in
SUMO, fits the calibration again with its runs among the exploration policies', and trains again.
Here, on a city no scenario of this repository names (SUMO's ``netgenerate`` spider, partitioned
and with the demand raised so that the fleet is short; or ``--scenario``), round 1 calibrates on
the exploration policies (stay, uniform, min-cost-flow, mix0.3), and every round r fits on those
and every earlier round's learner (``cdec-sumo calibrate``'s runs and fit, fit seeds
``--fit-seeds``), trains ``--algo`` ``--minutes`` CPU minutes on that model, and runs it in SUMO on
the fit and test seeds. Per round it prints, on the test seeds: the learner's served passengers
in SUMO and in the model it was trained on (run from the SUMO run's demand and initial counts,
as ``validate`` does), stay's in both, the share of the taxis the learner moved, and where its
moves went against the fitted trips per taxi (``kappa``, its mean over the periods) of each zone;
then, one period at a time (the model given SUMO's own counts and demand), where the model's
error on the learner sits: in the zone it sent its moves to, or in the others.

    python benchmarks/on_policy_rounds.py [--rounds 3] [--minutes 1.5] [--algo fafc]
                                          [--fit-seeds 0 1] [--test-seeds 2] [--workers 2]
                                          [--scenario PATH] [--cache benchmarks/_cache/on_policy]

Everything is kept in ``--cache`` (the city, SUMO runs, calibrations, checkpoints), so an
interrupted run resumes. Last line: ``learner_sumo=<a>,<b>,... stay_sumo=<s> learner_model=<a'>,...
stay_model=<s'>,...`` (per round, means over the test seeds).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.calibration import neighbour_shares, predict, save_calibration  # noqa: E402
from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.parallel import add_parallel_args  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.calibrate import collect, collected, fit_scenario, modelled_served, observations  # noqa: E402
from cdec_sumo.sumo.validate import prepare  # noqa: E402
import local_shares  # noqa: E402
import sumo_validate  # noqa: E402

EXPLORE = ["stay", "uniform", "min-cost-flow", "mix0.3"]
# netgenerate options, zones, trips per period, taxis: a city the fleet cannot serve (~40% unserved under stay)
SPIDER = (["--spider", "--spider.arm-number", "7", "--spider.circle-number", "4", "--spider.space-radius", "120",
           "--default.lanenumber", "1", "--tls.guess", "true", "--seed", "13"], 6, 330, 60)


def served_by(rows: pd.DataFrame, policy: str, seeds: list[int]) -> float:
    """Mean over ``seeds`` of the passengers SUMO served in ``policy``'s runs."""
    mine = rows[(rows["policy"] == policy) & rows["seed"].isin(seeds)]
    return float((mine["own"] + mine["cross"]).sum()) / len(seeds)


def modelled(scen_path: Path, policy: str, seeds: list[int], episodes: int) -> float:
    """What the calibrated scenario's model says ``policy`` serves, from each seed's demand and
    initial counts (the mean of ``episodes`` episodes, then over the seeds)."""
    scen = load_scenario(scen_path)
    return float(np.mean([modelled_served(scen, policy, prepare(scen, seed), episodes) for seed in seeds]))


def one_step(cal, rows: pd.DataFrame, zones: list[str], W: np.ndarray, zone: int) -> dict:
    """The calibrated service given each period's own SUMO counts and demand (``rows``: runs x
    periods x zones), in zone ``zone`` and in the others: SUMO's served and the model's, and the
    taxis there per period."""
    obs = observations(rows, zones)
    model = predict(cal, obs, W).served
    sumo = obs.own + obs.cross
    return dict(taxis=float(obs.nhat[:, zone].mean()), sumo_there=float(sumo[:, zone].sum()),
                model_there=float(model[:, zone].sum()), sumo_else=float(np.delete(sumo, zone, 1).sum()),
                model_else=float(np.delete(model, zone, 1).sum()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=1.5, help="CPU minutes of training per round (default 1.5)")
    ap.add_argument("--algo", default="fafc")
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--test-seeds", type=int, nargs="+", default=[2])
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--scenario", default=None, help="a scenario with a [network] instead of the generated spider city")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "on_policy"))
    add_parallel_args(ap, default=2)
    args = ap.parse_args(argv)
    if set(args.fit_seeds) & set(args.test_seeds):
        ap.error("--test-seeds must differ from --fit-seeds")
    cache = Path(args.cache).resolve()
    if args.scenario:
        plain_path = Path(args.scenario)
        folder = cache / load_scenario(plain_path).name
    else:
        folder = cache / "spider"
        plain_path = local_shares.build_city(folder, *SPIDER)
    plain = load_scenario(plain_path)
    seeds = list(args.fit_seeds) + list(args.test_seeds)
    runs = folder / "runs"
    print(f"# python benchmarks/on_policy_rounds.py --rounds {args.rounds} --minutes {args.minutes:g} --algo {args.algo}"
          f" --fit-seeds {' '.join(map(str, args.fit_seeds))} --test-seeds {' '.join(map(str, args.test_seeds))}"
          + (f" --scenario {args.scenario}" if args.scenario else ""))
    print(f"{plain.name}: {plain.n_zones} zones, {plain.fleet_size} taxis, {plain.horizon} periods, "
          f"{np.asarray(plain.demand_mean).sum() / plain.horizon:.0f} trips per period", flush=True)
    zones = list(plain.zone_ids)
    W = neighbour_shares(plain.neighbors, len(zones))
    learners: list[str] = []
    steps = []
    table = []
    for r in range(1, args.rounds + 1):
        rows = collect(plain, EXPLORE + learners, seeds, runs, workers=args.workers, address=args.address)
        fit_rows = rows[rows["seed"].isin(args.fit_seeds)]
        with contextlib.redirect_stderr(io.StringIO()):
            cal = fit_scenario(fit_rows, plain, progress=False)
        cal.meta.update({"scenario": plain.name, "policies": EXPLORE + [Path(c).name for c in learners],
                         "fit_seeds": list(args.fit_seeds), "round": r})
        cal_path = folder / f"calibration-round{r}.toml"
        save_calibration(cal, cal_path)
        scen_path = sumo_validate.scenario_naming(plain, cal_path, plain_path.with_name(f"round{r}.toml"))
        scen = load_scenario(scen_path)
        ckpt = folder / f"{args.algo}-round{r}-{args.minutes:g}min.pt"
        sumo_validate.cached_learner(args.algo, f"round {r}: {args.algo}", scen, TaxiDomain(scen), ckpt, args.minutes)
        learners.append(str(ckpt))
        mine = collect(plain, [str(ckpt)], seeds, runs, workers=args.workers, address=args.address)
        test = mine[mine["seed"].isin(args.test_seeds)]
        moved = float(test["out"].sum() / test["nhat"].sum())
        moves = collected("moves", [str(ckpt)], list(args.test_seeds), runs)
        share = moves["target"].value_counts(normalize=True).reindex(zones).fillna(0.0).to_numpy()
        kappa = cal.kappa.mean(0)
        top = int(np.argmax(share))
        table.append(dict(round=r, sumo=served_by(mine, str(ckpt), args.test_seeds),
                          model=modelled(scen_path, str(ckpt), args.test_seeds, args.episodes),
                          stay_sumo=served_by(rows, "stay", args.test_seeds),
                          stay_model=modelled(scen_path, "stay", args.test_seeds, args.episodes),
                          moved=moved, top=zones[top], top_share=float(share[top]), top_kappa=float(kappa[top]),
                          kappa_rank=int((kappa > kappa[top]).sum()) + 1, kappa_lo=float(kappa.min()),
                          kappa_hi=float(kappa.max()), rho=float(cal.rho)))
        t = table[-1]
        steps.append({who: one_step(cal, frame[(frame["policy"] == name) & frame["seed"].isin(args.test_seeds)],
                                    zones, W, top)
                      for who, name, frame in (("stay", "stay", rows), (args.algo, str(ckpt), mine))})
        print(f"round {r}: fitted on {len(EXPLORE) + r - 1} policies (rho {t['rho']:.2f}, mean kappa per zone "
              f"{t['kappa_lo']:.2f}..{t['kappa_hi']:.2f}); {args.algo} serves {t['sumo']:.0f} in SUMO, its model says "
              f"{t['model']:.0f} ({(t['model'] - t['sumo']) / t['sumo']:+.1%}); stay {t['stay_sumo']:.0f} in SUMO, "
              f"{t['stay_model']:.0f} in the model; it moved {moved:.0%} of the taxis, {t['top_share']:.0%} of its moves "
              f"to {t['top']} (kappa {t['top_kappa']:.2f}, rank {t['kappa_rank']} of {len(zones)})", flush=True)
    print()
    print(f"{'round':>5} {'learner SUMO':>13} {'its model':>10} {'err':>7} {'stay SUMO':>10} {'stay model':>11} "
          f"{'moved':>6} {'top target':>11} {'its kappa rank':>15}")
    for t in table:
        print(f"{t['round']:>5} {t['sumo']:>13.0f} {t['model']:>10.0f} {(t['model'] - t['sumo']) / t['sumo']:>+7.1%} "
              f"{t['stay_sumo']:>10.0f} {t['stay_model']:>11.0f} {t['moved']:>6.0%} "
              f"{t['top'] + ' ' + format(t['top_share'], '.0%'):>11} {t['kappa_rank']:>15}")
    print("one period at a time (the model given SUMO's own counts and demand of each period, test seeds): "
          "the zone the learner sent its moves to, and the others")
    print(f"{'round':>5} {'policy':>8} {'taxis there':>12} {'served there: SUMO':>19} {'model':>7} "
          f"{'elsewhere: SUMO':>16} {'model':>7}")
    for t, step in zip(table, steps):
        for who, v in step.items():
            print(f"{t['round']:>5} {who:>8} {v['taxis']:>12.1f} {v['sumo_there']:>19.0f} {v['model_there']:>7.0f} "
                  f"{v['sumo_else']:>16.0f} {v['model_else']:>7.0f}")
    later = collect(plain, learners, list(args.test_seeds), runs, progress=False)  # every learner, the last fit
    print("the last round's fit on every learner (test seeds): " + ", ".join(
        f"round {k + 1} {modelled(scen_path, c, args.test_seeds, args.episodes) / served_by(later, c, args.test_seeds) - 1:+.1%}"
        for k, c in enumerate(learners)))
    print("learner_sumo=" + ",".join(f"{t['sumo']:.0f}" for t in table) + f" stay_sumo={table[0]['stay_sumo']:.0f} "
          "learner_model=" + ",".join(f"{t['model']:.0f}" for t in table) + " stay_model="
          + ",".join(f"{t['stay_model']:.0f}" for t in table))
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
