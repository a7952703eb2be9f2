"""MCAC and CCAC on the calibrated model: a global critic that serves as the domain does, against the hard minimum.

MCAC and CCAC learn from the slopes of the global critic ``Q_w(n_sa, d)`` in the counts, and the
critic's structure fixes those slopes (``cdec_sumo.learn.critics``). Before session 16, on a
calibrated domain, its served trips were ``min(d, kappa x taxis)`` plus the neighbours' stage:
no ``rho`` (a taxi that moved in has only that share of a stayer's capacity), no moves not made,
no smooth saturation. Now they are the domain's own calibrated service. For each city of
``benchmarks/local_shares.py`` (generated with SUMO's ``netgenerate``, the demand raised so that
the fleet is short; its calibration is shared with that benchmark's cache), this trains MCAC
and CCAC ``--minutes`` CPU minutes on the calibrated model with each critic (:class:`HardMin`,
the structure before), and reports each policy's objective in the calibrated model (its mean
over ``--episodes`` episodes) and its served passengers in SUMO on the test seeds, beside the
rules' runs of the calibration (same demand and fleet).

    python benchmarks/critic_structure.py [--minutes 2] [--seeds 1 2] [--cache benchmarks/_cache/local_shares]

Everything is kept in ``--cache``, so an interrupted run resumes. Last line:
``service_wins=<k>/<n> served_ratio=<r>``: the (city, learner, seed) runs where the critic with
the domain's service serves more in SUMO than the hard minimum, and the mean ratio of their
served passengers.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.learn import critics  # noqa: E402
from cdec_sumo.learn.commands import evaluate_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.sumo.calibrate import exploration_policy  # noqa: E402
import local_shares  # noqa: E402
import sumo_validate  # noqa: E402

LEARNERS = ("mcac", "ccac")


class HardMin(critics.TaxiGlobalCritic):
    """The taxi critic's calibrated structure before session 16: ``min(d, kappa nhat)`` and the
    neighbours' stage by hard minima, every move made, a moved taxi's capacity a stayer's."""

    def flows(self, n_sa, dz, t):
        nhat = n_sa.flatten(-2) @ self.arrive
        kappa = self.kappa.mean(0) if t is None else self.kappa[t]
        cap = kappa * nhat
        own = torch.minimum(dz, cap)
        served = own + self.beta * torch.minimum(dz - own, (cap - own) @ self.shares)
        return nhat, served, served, torch.zeros_like(nhat)


@contextlib.contextmanager
def critic(cls):
    """Learners made inside build their taxi critic as ``cls``."""
    saved = critics.TaxiGlobalCritic
    critics.TaxiGlobalCritic = cls
    try:
        yield
    finally:
        critics.TaxiGlobalCritic = saved


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cities", nargs="+", default=list(local_shares.CITIES), choices=list(local_shares.CITIES))
    ap.add_argument("--minutes", type=float, default=2.0, help="CPU minutes of training per learner and critic")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2], help="SUMO test seeds (fit seed: 0)")
    ap.add_argument("--episodes", type=int, default=96, help="count-model episodes of each policy's objective")
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "local_shares"))
    args = ap.parse_args(argv)
    if 0 in args.seeds:
        ap.error("--seeds: 0 is the fit seed")
    torch.set_num_threads(1)
    cache = Path(args.cache).resolve()
    print(f"# python benchmarks/critic_structure.py --minutes {args.minutes:g} --seeds {' '.join(map(str, args.seeds))}")
    arms = (("service", critics.TaxiGlobalCritic), ("hard-min", HardMin))
    wins, ratios = 0, []
    for name in args.cities:
        scen_path, rules = local_shares.calibrated(local_shares.make_city(name, cache), args.seeds, cache)
        scen = load_scenario(scen_path)
        domain = TaxiDomain(scen)
        cal = domain.calibration
        print(f"{name}: {scen.n_zones} zones, {scen.fleet_size} taxis, {scen.horizon} periods; calibrated rho "
              f"{cal.rho:.2f}, sharpness {cal.sharpness:g}, kappa {cal.kappa.min():.2f}..{cal.kappa.max():.2f}", flush=True)
        served, objective = {}, {}
        for algo in LEARNERS:
            for label, cls in arms:
                ckpt = cache / name / f"{algo}-{label}-{args.minutes:g}min.pt"
                with critic(cls):
                    policy = sumo_validate.cached_learner(algo, f"{name}: {algo} ({label} critic)", scen, domain, ckpt,
                                                          args.minutes)
                objective[(algo, label)] = float(evaluate_policy(domain, policy, args.episodes, seed=123)["objective"].mean())
                for seed in args.seeds:
                    kept = cache / name / f"run-{algo}-{label}-{args.minutes:g}min-{seed}.json"
                    if not kept.exists():
                        row = sumo_validate.run_one(str(scen_path), seed, f"{algo}-{label}", str(ckpt), 8, False)
                        kept.write_text(json.dumps(row))
                    served[(algo, label, seed)] = json.loads(kept.read_text())["served"]
        rule_obj = {p: float(evaluate_policy(domain, exploration_policy(p, scen, domain), args.episodes, seed=123)
                             ["objective"].mean()) for p in local_shares.RULES}
        print(f"{'policy':<24}{'model objective':>16}" + "".join(f"{'SUMO seed ' + str(s):>14}" for s in args.seeds))
        for p in local_shares.RULES:
            print(f"{p:<24}{rule_obj[p]:>16.0f}" + "".join(f"{rules.loc[p, s]:>14.0f}" for s in args.seeds))
        for algo in LEARNERS:
            for label, _ in arms:
                print(f"{algo + ', ' + label + ' critic':<24}{objective[(algo, label)]:>16.0f}"
                      + "".join(f"{served[(algo, label, s)]:>14.0f}" for s in args.seeds))
        for algo in LEARNERS:
            for s in args.seeds:
                a, b = served[(algo, "service", s)], served[(algo, "hard-min", s)]
                wins += a > b
                ratios.append(a / b)
                best = max(local_shares.RULES, key=lambda p: rules.loc[p, s])
                print(f"{name} {algo} seed {s}: service / hard-min critic {a / b:.3f}; best rule {best} "
                      f"{rules.loc[best, s]:.0f}")
    print(f"service_wins={wins}/{len(ratios)} served_ratio={np.mean(ratios):.3f}")
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(__import__("io").StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
