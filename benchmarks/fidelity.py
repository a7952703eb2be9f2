"""How well the count model predicts SUMO, before and after calibration, policy by policy.

For each scenario: calibrate on ``--fit-seeds`` (``cdec-sumo calibrate``'s runs and fit, the
exploration policies of ``--explore``), then run every policy of ``--policies`` in SUMO on
``--test-seeds`` (never used for fitting) and the count model with the same policy, demand
realisation and initial counts, once as the thesis model and once calibrated. Per policy and
seed: |served error| and |revenue error| of the episode totals, ``(model - SUMO) / SUMO``, and
the per-period total variation of the zone counts ``n_s`` (share of the fleet placed in other
zones), and the calibrated model's mean served (its ranking's numbers); per scenario, Kendall's
tau between the model's ranking of the policies (mean served)
and SUMO's, and the ranking by intervals: of the policy pairs SUMO tells apart (paired over the
test seeds), how many the model orders as SUMO does.

Policies: stay, greedy, plus-one, min-cost-flow, oaa, learned fAfC / MCAC / CCAC (trained
``--train-minutes`` CPU minutes, or ``--train-iters`` iterations, on the *uncalibrated* count model, or ``--checkpoints
DIR/<scenario>-<algo>.pt``) and SUMO's own dispatch (``sumo-native``, only where the fleet
has at most ``--native-max-taxis``; the model's stand-in for it is ``stay``, no repositioning,
on the service fitted to SUMO's own dispatch runs of the fit seeds).

    python benchmarks/fidelity.py [--scenarios grid4-event grid9 lux] [--fit-seeds 0 1]
                                  [--test-seeds 2 3 4] [--workers 2] [--cache benchmarks/_cache/fidelity]

Every SUMO run is cached (``sumo-runs/``: one JSON per run with its counts and KPIs, a learner's
named with its checkpoint's digest, so a retrained learner runs again; calibration runs as
``cdec-sumo calibrate`` keeps them), so an interrupted benchmark resumes; the count
models' side is recomputed from them every time (a change of the model needs no SUMO run). Last line:
``served_err_max_before=<a> served_err_max_after=<b> ns_tv_after=<c> rank_tau_after=<d>``
(a, b: largest |served error| over policies, seeds and scenarios; c: largest mean n_s total
variation after calibration; d: smallest Kendall's tau after calibration). Printed beside
n_s TV: the same for one episode of the calibrated model against its own mean (the model's own
sampling noise), and SUMO against SUMO: the same policy run again on the same demand and
initial counts with passengers and taxis placed in their zones by another seed
(``PLACE_OFFSET``; every policy where the fleet has at most ``FLOOR_ALL_MAX_TAXIS`` taxis, stay
alone elsewhere), i.e. the part of TV that no count model can predict, since it sees zones only;
where every policy is placed, it is placed a second time (``PLACE_OFFSET_2``), and from the three
runs the file prints what a model that knew SUMO's mean exactly would still show against one run
(:func:`perfect_floor`; about 1/sqrt(2) of SUMO against SUMO: one draw against a mean), and the
largest such floor over the policies. Also each exploration
policy's mean passenger wait per period on the fit seeds (:func:`waits`): where SUMO's own
dispatch lets the waits climb while the bridge's level off, its served count collapses at a
period that varies by seed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import io
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from cdec_sumo.calibration import save_calibration  # noqa: E402
from cdec_sumo.parallel import add_parallel_args, job_name, run_jobs  # noqa: E402
from tqdm import tqdm  # noqa: E402
from cdec_sumo.domains.taxi import TaxiDomain  # noqa: E402
from cdec_sumo.registry import make_policy  # noqa: E402
from cdec_sumo.scenario import load_scenario  # noqa: E402
from cdec_sumo.stats import kendall_tau, t_halfwidth  # noqa: E402
from cdec_sumo.sumo.calibrate import (DEFAULT_POLICIES, NATIVE_MAX_TAXIS, checkpoint_tag, collect, collected,  # noqa: E402
                                      fit_scenario)  # noqa: E402
from cdec_sumo.sumo.validate import NATIVE, compare, model_rollout, prepare, run_in_sumo, total_errors  # noqa: E402
from sumo_validate import cached_learner, shown  # noqa: E402

SCENARIOS = ("grid4-event", "grid9", "lux")
RULES = ("stay", "greedy", "plus-one", "min-cost-flow", "oaa")
LEARNERS = ("fafc", "mcac", "ccac")
STAND_IN = {NATIVE: "stay"}
NATIVE_COMPARED = 500  # largest fleet whose SUMO dispatch is run and compared (--native-max-taxis)
FLOOR_POLICY, PLACE_OFFSET = "stay", 1000  # SUMO against itself: placed with seed + 1000 (stay on every scenario)
PLACE_OFFSET_2 = 2000  # and with seed + 2000 where every policy is placed: the floor of a perfect model
FLOOR_ALL_MAX_TAXIS = 500  # and every policy where the fleet has at most this many taxis (cheap runs)

@dataclass
class Recorded:
    """What :func:`~cdec_sumo.sumo.validate.compare` reads of a SUMO run, kept in the cache."""

    periods_done: int
    n_s: np.ndarray  # [periods_done + 1, S]
    kpis: pd.DataFrame  # requests, served, revenue per finished period

    @property
    def counts(self):
        return SimpleNamespace(n_s=self.n_s[None])

    @classmethod
    def of(cls, row: dict) -> "Recorded":
        return cls(row["periods_done"], np.asarray(row["n_s"], float), pd.DataFrame(row["kpis"]))


def sumo_run(scenario: str, policy: str, seed: int, spec: str, place_seed: int | None = None) -> dict:
    """One SUMO run of ``policy`` (``spec``: a name or checkpoint make_policy reads): its totals,
    per-period KPIs and counts ``n_s``. Only SUMO's side is cached; the models' side is computed
    from it each time (:func:`model_errors`), so a change of the model needs no SUMO run.
    ``place_seed``: passengers and taxis placed in their zones with that seed (same demand)."""
    scen = load_scenario(ROOT / "scenarios" / scenario)
    setup = prepare(scen, seed, place_seed)
    native = policy == NATIVE
    with tempfile.TemporaryDirectory() as tmp:
        outcome = run_in_sumo(setup, policy, Path(tmp), native=native,
                              policy=None if native else make_policy(spec, scen, setup.domain), write=False)
    res, tot = outcome.result, outcome.totals()
    h = res.periods_done
    return dict(scenario=scenario, policy=policy, seed=seed, status=res.status, served=tot["served"],
                revenue=tot["revenue"], requests=tot["requests"], periods_done=h,
                n_s=res.counts.n_s[0, : h + 1].tolist(),
                kpis={c: res.kpis[c].to_numpy(float).tolist() for c in ("requests", "served", "revenue")})


def model_errors(row: dict, spec: str, calibration: Path, episodes: int) -> dict:
    """The thesis model's (``before``) and the calibrated one's (``after``) errors against the
    SUMO run ``row``: same policy, demand realisation and ``n_s(0)``."""
    scen = load_scenario(ROOT / "scenarios" / row["scenario"])
    setup = prepare(scen, row["seed"])
    native = row["policy"] == NATIVE
    models = {"before": setup.domain,
              "after": TaxiDomain(dataclasses.replace(scen, calibration=calibration), native=native)}
    policy = make_policy(spec, scen, setup.domain)
    out = dict(row)
    for side, model in models.items():
        s = dataclasses.replace(setup, domain=model)
        err = total_errors(compare(s, Recorded.of(row), model_rollout(s, policy, episodes)))
        for k in ("served_err", "revenue_err", "ns_tv"):
            out[f"{k}_{side}"] = err[k]
    return out


def fit_key(rows: pd.DataFrame, fleet: bool) -> str:
    """A digest of what a fit of ``rows`` depends on: the rows, the fleet-stage flag and the
    fitting code's source (``cdec_sumo/calibration.py``, ``cdec_sumo/sumo/calibrate.py``)."""
    import hashlib

    h = hashlib.sha256(pd.util.hash_pandas_object(rows, index=False).to_numpy().tobytes())
    h.update(f"fleet={bool(fleet)}".encode())
    for src in ("cdec_sumo/calibration.py", "cdec_sumo/sumo/calibrate.py"):
        h.update((ROOT / src).read_bytes())
    return h.hexdigest()


def fitted(path: Path, rows: pd.DataFrame, scen, fleet: bool, meta: dict):
    """The calibration of ``rows`` (:func:`~cdec_sumo.sumo.calibrate.fit_scenario`) written to
    ``path``, or the one there already where the same code fitted it to the same rows (the
    digest beside it, ``<path>.fitkey``, :func:`fit_key`): a rerun skips a fit of minutes (grid9:
    ~7). A fit that gives the file's very bytes leaves it as it is, so the checkpoints trained on
    it (their check hashes it) still load."""
    import os

    from cdec_sumo.calibration import load_calibration

    key, stamp = fit_key(rows, fleet), path.with_name(path.name + ".fitkey")
    if path.exists() and stamp.exists() and stamp.read_text() == key:
        return load_calibration(path, list(scen.zone_ids), scen.horizon)
    cal = fit_scenario(rows, scen, fleet=fleet)  # (fleet: --fleet-stage)
    cal.meta.update(meta)
    new = path.with_name(path.name + ".new")
    save_calibration(cal, new)
    if path.exists() and path.read_bytes() == new.read_bytes():
        new.unlink()
    else:
        os.replace(new, path)
    stamp.write_text(key)
    return cal


def fit_cached(name: str, scen, explore: list[str], fit_seeds: list[int], cache: Path, workers: int = 1,
               address: str | None = None, fleet: bool = False):
    """``(calibration, path)``: the scenario's calibration fitted to the runs of ``explore`` on
    ``fit_seeds`` (made where missing and kept as ``cdec-sumo calibrate`` keeps them, in
    ``cache/<name>/calibration-runs``), written to ``cache/<name>/calibration.toml``, always the
    current code's fit of the cached runs (:func:`fitted`: fitted again where the code or the
    runs changed); a learner trained on an older fit is trained again (its checkpoint's check)."""
    rows = collect(scen, explore, list(fit_seeds), cache / name / "calibration-runs", workers=workers,
                   address=address)
    path = cache / name / "calibration.toml"
    cal = fitted(path, rows, scen, fleet, {"scenario": name, "policies": list(explore), "fit_seeds": list(fit_seeds)})
    return cal, path


def calibrate(name: str, scen, args, cache: Path) -> Path:
    """The scenario's calibration file (:func:`fit_cached`), with a ``[native]`` part fitted on
    SUMO's own dispatch where the fleet allows."""
    explore = list(args.explore) + ([NATIVE] if scen.fleet_size <= min(args.native_max_taxis, NATIVE_MAX_TAXIS)
                                    and NATIVE in args.policies else [])
    cal, path = fit_cached(name, scen, explore, args.fit_seeds, cache, args.workers, args.address,
                           getattr(args, "fleet_stage", False))
    print(f"{name}: calibrated on {len(explore) * len(args.fit_seeds)} SUMO runs ({', '.join(explore)}): kappa "
          f"{cal.kappa.min():.2f}..{cal.kappa.max():.2f}, beta {cal.beta.min():.2f}..{cal.beta.max():.2f}, rho {cal.rho:.2f}, "
          f"sharpness {cal.sharpness:g}, offer {cal.offer}"
          + ("" if not getattr(args, "fleet_stage", False) else ", no fleet stage" if cal.fleet() is None else
             f", fleet stage K {cal.fleet_trips:.2f} eta {cal.move_time:.2f} p {cal.fleet_sharpness:g}")
          + f" ({shown(path)})", flush=True)
    return path


def waits(name: str, args, cache: Path) -> str:
    """Each exploration policy's mean passenger wait (request to pick-up) per period, over the
    fit seeds' calibration runs: where SUMO's own dispatch sends taxis from ever farther away
    (the waits climb through the episode while the bridge's stay level), the collapse comes at a
    period that differs by seed, which no count model of zone counts sees coming."""
    pols = list(args.explore) + [NATIVE]
    rides = collected("rides", pols, list(args.fit_seeds), cache / name / "calibration-runs")
    if rides.empty:
        return ""
    mean = rides.groupby(["policy", "period"])["wait_s"].mean()
    parts = [f"{p} {' '.join(f'{v:.0f}' for v in mean[p].to_numpy())}" for p in pols if p in mean.index.get_level_values(0)]
    return (f"{name:<12}mean passenger wait per period (s, fit seeds {' '.join(map(str, args.fit_seeds))}): "
            + "; ".join(parts))


def tv_floor(name: str, calibration: Path, seeds: list[int], episodes: int) -> float:
    """Mean n_s total variation of one episode of the calibrated model against the model's own
    mean, under stay: what sampling noise alone gives (one SUMO run is one draw, the model side
    a mean)."""
    from cdec_sumo.sumo.validate import ns_tv

    scen = load_scenario(ROOT / "scenarios" / name)
    dom = TaxiDomain(dataclasses.replace(scen, calibration=calibration))
    vals = []
    for seed in seeds:
        setup = dataclasses.replace(prepare(scen, seed), domain=dom)
        ro = model_rollout(setup, make_policy("stay", scen, dom), max(episodes, 8))
        n_s = ro.counts.n_s[:, : dom.horizon].astype(float)  # [E, H, S]
        vals.append(float(ns_tv(dom, n_s, n_s.mean(0)).mean()))
    return float(np.mean(vals))


@functools.lru_cache(maxsize=None)
def thesis_domain(scenario: str) -> TaxiDomain:
    """The thesis model of ``scenarios/<scenario>`` (its zones and states), made once."""
    return TaxiDomain(load_scenario(ROOT / "scenarios" / scenario))


def sumo_tv(a: dict, b: dict) -> float:
    """Mean per-period n_s total variation between two SUMO runs of one scenario."""
    from cdec_sumo.sumo.validate import ns_tv

    dom = thesis_domain(a["scenario"])
    h = min(a["periods_done"], b["periods_done"])
    return float(ns_tv(dom, np.asarray(a["n_s"])[:h], np.asarray(b["n_s"])[:h]).mean())


def floor_policies(scen, args) -> list[str]:
    """The policies whose SUMO runs are run a second time, placed with another seed: every one
    where the fleet is small enough for the runs to be cheap, else stay alone."""
    if scen.fleet_size <= FLOOR_ALL_MAX_TAXIS:
        return [p for p in args.policies if p != NATIVE or scen.fleet_size <= args.native_max_taxis]
    return [FLOOR_POLICY] if FLOOR_POLICY in args.policies else []


def zone_series(row: dict) -> np.ndarray:
    """A SUMO run's taxis per zone at the start of each finished period [periods_done, Z]."""
    from cdec_sumo.sumo.validate import _zone_counts

    return _zone_counts(thesis_domain(row["scenario"]), np.asarray(row["n_s"], float)[: row["periods_done"]])


def perfect_floor(runs: list[dict]) -> float:
    """The n_s TV a model that knew SUMO's mean exactly would show against one SUMO run, from
    three runs of one policy, demand and ``n_s(0)`` placed with three seeds: per period, the
    mean TV of a run against another (``a``) and against the mean of the other two (``b``)
    fit ``TV_k^2 = alpha + beta / k`` (k runs averaged: sampling noise adding up like
    variances), whose ``k -> inf`` limit is ``sqrt(2 b^2 - a^2)``; the mean over the periods."""
    series = [zone_series(r) for r in runs]
    h = min(len(z) for z in series)
    z = np.stack([z[:h] for z in series])  # [3, h, Z]
    M = thesis_domain(runs[0]["scenario"]).fleet_size

    def tv(x, y):
        return np.abs(x - y).sum(-1) / (2 * M)

    a = np.mean([tv(z[i], z[j]) for i in range(3) for j in range(i + 1, 3)], axis=0)
    b = np.mean([tv(z[i], z[[j for j in range(3) if j != i]].mean(0)) for i in range(3)], axis=0)
    return float(np.sqrt(np.maximum(2 * b ** 2 - a ** 2, 0.0)).mean())


def sumo_floors(name: str, rows: list[dict], placed: dict, policies: list[str]) -> tuple[str, list[float]]:
    """Per policy (means over the test seeds): SUMO's n_s TV against SUMO (the run placed with
    another seed), where the run is placed twice the TV a perfect zone-level model would still
    show (:func:`perfect_floor`), and the calibrated model's; and those floors."""
    parts, floors = [], []
    for policy in policies:
        mine = [r for r in rows if r["scenario"] == name and r["policy"] == policy
                and (name, policy, r["seed"], PLACE_OFFSET) in placed]
        if not mine:
            continue
        sumo = np.mean([sumo_tv(r, placed[(name, policy, r["seed"], PLACE_OFFSET)]) for r in mine])
        model = np.mean([r["ns_tv_after"] for r in mine])
        twice = [r for r in mine if (name, policy, r["seed"], PLACE_OFFSET_2) in placed]
        if twice:
            floor = np.mean([perfect_floor([r, placed[(name, policy, r["seed"], PLACE_OFFSET)],
                                            placed[(name, policy, r["seed"], PLACE_OFFSET_2)]]) for r in twice])
            floors.append(float(floor))
            parts.append(f"{policy} {sumo:.1%}, perfect {floor:.1%}, model {model:.1%}")
        else:
            parts.append(f"{policy} {sumo:.1%}, model {model:.1%}")
    if not parts:
        return "", floors
    return (f"{name:<12}n_s TV of SUMO against SUMO (same demand and n_s(0), passengers and taxis placed in their "
            f"zones with another seed), of a perfect zone-level model against one SUMO run (placed three ways: "
            f"perfect_floor), and of the calibrated model, per policy: " + "; ".join(parts)), floors


def separated_pairs(name: str, rows: list[dict], policies: list[str], model_rank: dict, seeds: list[int]) -> str:
    """The policy pairs SUMO tells apart (the 95% t-interval of their served difference, paired
    by test seed, excludes 0), and how many of them each model orders as SUMO does: the
    ranking by intervals, where Kendall's tau counts every pair, ties within noise too."""
    served = np.array([[next((r["served"] for r in rows if r["scenario"] == name and r["policy"] == p
                              and r["seed"] == s), math.nan) for s in seeds] for p in policies])  # [P, seeds]
    pairs = [(i, j) for i in range(len(policies)) for j in range(i + 1, len(policies))]
    apart = []
    for i, j in pairs:
        diff = served[i] - served[j]
        if np.isfinite(diff).all() and len(diff) >= 2 and abs(diff.mean()) > t_halfwidth(diff):
            apart.append((i, j, np.sign(diff.mean())))
    if not pairs:
        return ""
    agree = {side: sum(np.sign(model_rank[side][i] - model_rank[side][j]) == sign for i, j, sign in apart)
             for side in ("before", "after")}
    wrong = [f"{policies[i]} {'>' if sign > 0 else '<'} {policies[j]}" for i, j, sign in apart
             if np.sign(model_rank["after"][i] - model_rank["after"][j]) != sign]
    return (f"{name:<12}policy pairs SUMO tells apart (paired 95% interval over the test seeds): {len(apart)} of "
            f"{len(pairs)}; the model orders them as SUMO does: before {agree['before']}, after {agree['after']}"
            + (f" (after, ordered otherwise than SUMO's {', '.join(wrong)})" if wrong else ""))


def policy_specs(name: str, scen, domain, args, cache: Path) -> dict[str, str]:
    """What make_policy reads for each of ``args.policies`` on the model's side: the name, the
    stand-in for SUMO's own dispatch, or a learner's checkpoint (``args.checkpoints``' or
    ``cache/<name>/<name>-<algo>.pt``, trained on the thesis model ``domain`` where missing)."""
    specs = {}
    for policy in args.policies:
        model_side = STAND_IN.get(policy, policy)
        specs[policy] = model_side
        if model_side in LEARNERS:
            budget = f"-{args.train_iters}it" if args.train_iters and not args.checkpoints else ""
            ckpt = (Path(args.checkpoints) if args.checkpoints else cache / name) / f"{name}-{model_side}{budget}.pt"
            cached_learner(model_side, f"{name}: {model_side}", scen, domain, ckpt, args.train_minutes,
                           iters=args.train_iters)
            specs[policy] = str(ckpt)
    return specs


def add_learner_args(ap: argparse.ArgumentParser) -> None:
    """The learners' budget and checkpoints (:func:`policy_specs`)."""
    ap.add_argument("--train-minutes", type=float, default=2.0, help="CPU minutes per learner and scenario")
    ap.add_argument("--train-iters", type=int, default=None,
                    help="train each learner this many iterations instead (the same checkpoints on any machine)")
    ap.add_argument("--checkpoints", default=None, help="folder of <scenario>-<algo>.pt checkpoints to use")


def add_fleet_arg(ap: argparse.ArgumentParser) -> None:
    """``--fleet-stage``: the calibrations try the fleet stage too (``calibrate --fleet-stage``)."""
    ap.add_argument("--fleet-stage", action="store_true",
                    help="fit the calibrations with the fleet stage tried too (as calibrate --fleet-stage)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--policies", nargs="+", default=list(RULES + LEARNERS) + [NATIVE])
    ap.add_argument("--explore", nargs="+", default=list(DEFAULT_POLICIES), help="calibration's exploration policies")
    ap.add_argument("--fit-seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--test-seeds", type=int, nargs="+", default=[2, 3, 4],
                    help="SUMO seeds of the comparison, never fitted on (SUMO's ranking of the policies on one "
                         "seed agrees with another's to a Kendall's tau of only +0.4..+0.7 here: SUMO's ranking "
                         "is the mean over these)")
    ap.add_argument("--episodes", type=int, default=32,
                    help="count-model episodes per SUMO run (SUMO's run is set against their mean: with few, the "
                         "mean's own sampling noise adds to n_s TV and moves the rankings; 8 gave TV up to 1.6 points "
                         "higher on grid9)")
    add_learner_args(ap)
    add_fleet_arg(ap)
    ap.add_argument("--native-max-taxis", type=int, default=NATIVE_COMPARED)
    add_parallel_args(ap, default=2)
    ap.add_argument("--cache", default=str(ROOT / "benchmarks" / "_cache" / "fidelity"),
                    help="SUMO runs, calibrations and checkpoints; delete its sumo-runs and calibration-runs after "
                         "changing the SUMO side (the bridge, a network)")
    ap.add_argument("--rows", default=None, help="also write every run's errors (one row per policy, seed and "
                                                   "scenario) to this CSV file")
    args = ap.parse_args(argv)
    if set(args.fit_seeds) & set(args.test_seeds):
        ap.error("--test-seeds must differ from --fit-seeds")
    cache = Path(args.cache)
    todo, calibrations = [], {}
    for name in args.scenarios:
        scen = load_scenario(ROOT / "scenarios" / name)
        before = TaxiDomain(scen)
        calibrations[name] = calibrate(name, scen, args, cache)
        specs = policy_specs(name, scen, before, args, cache)
        for seed in args.test_seeds:
            for policy in args.policies:
                if policy == NATIVE and scen.fleet_size > args.native_max_taxis:
                    continue
                todo.append((name, policy, seed, specs[policy]))
            for policy in floor_policies(scen, args):  # SUMO against itself: the same run, placed otherwise
                todo.append((name, policy, seed, specs[policy], seed + PLACE_OFFSET))
                if scen.fleet_size <= FLOOR_ALL_MAX_TAXIS:
                    todo.append((name, policy, seed, specs[policy], seed + PLACE_OFFSET_2))

    def describe(r: dict) -> str:
        return f"served {r['served']:.0f} of {r['requests']:.0f} ({r['status']})"

    def run_name(job: tuple) -> str:  # a learner's runs are its checkpoint's: a retrained one runs again
        return job_name(job[:3]) + checkpoint_tag(job[3]) + (
            f"-placed{job[4]}" if len(job) > 4 else "")

    runs = run_jobs(sumo_run, todo, cache / "sumo-runs", workers=args.workers, address=args.address,
                    describe=describe, name=run_name)
    placed = {(job[0], job[1], job[2], job[4] - job[2]): r for r, job in zip(runs, todo) if len(job) > 4}
    runs, todo = zip(*[(r, job) for r, job in zip(runs, todo) if len(job) == 4])
    rows = [model_errors(r, job[3], calibrations[job[0]], args.episodes)
            for r, job in zip(tqdm(runs, desc="count models", leave=False), todo)]

    if args.rows:
        cols = ["scenario", "policy", "seed", "served", "requests"] + [
            f"{k}_{side}" for k in ("served_err", "revenue_err", "ns_tv") for side in ("before", "after")]
        pd.DataFrame(rows)[cols].to_csv(args.rows, index=False, float_format="%.5g")
    print()
    print(f"{'scenario':<12}{'policy':<15}{'served':>8}{'|served err|':>22}{'|revenue err|':>22}{'n_s TV':>18}"
          f"{'served':>10}")
    print(f"{'':<35}{'before':>11}{'after':>11}{'before':>11}{'after':>11}{'before':>9}{'after':>9}{'model':>10}")
    worst = {"before": 0.0, "after": 0.0}
    tv_after, taus, perfect = [], [], []
    for name in args.scenarios:
        sumo_rank, model_rank, shown = [], {"before": [], "after": []}, []
        for policy in args.policies:
            rs = [r for r in rows if r["scenario"] == name and r["policy"] == policy]
            if not rs:
                continue
            shown.append(policy)
            m = {k: float(np.mean([abs(r[k]) for r in rs])) for k in rs[0] if k.endswith(("_before", "_after"))}
            for side in worst:
                worst[side] = max(worst[side], max(abs(r[f"served_err_{side}"]) for r in rs))
                model_rank[side].append(np.mean([r["served"] * (1 + r[f"served_err_{side}"]) for r in rs]))
            sumo_rank.append(np.mean([r["served"] for r in rs]))
            tv_after.append(m["ns_tv_after"])
            print(f"{name:<12}{policy:<15}{np.mean([r['served'] for r in rs]):>8.0f}"
                  f"{m['served_err_before']:>11.1%}{m['served_err_after']:>11.1%}"
                  f"{m['revenue_err_before']:>11.1%}{m['revenue_err_after']:>11.1%}"
                  f"{m['ns_tv_before']:>9.1%}{m['ns_tv_after']:>9.1%}{model_rank['after'][-1]:>10.0f}")
        if line := waits(name, args, cache):
            print(line)
        floor = tv_floor(name, calibrations[name], args.test_seeds, args.episodes)
        print(f"{name:<12}n_s TV of one model episode against the model's mean (sampling noise alone, stay): "
              f"{floor:.1%}")
        line, floors = sumo_floors(name, rows, placed, shown)
        if line:
            print(line)
        perfect.extend(floors)
        tb, ta = kendall_tau(model_rank["before"], sumo_rank), kendall_tau(model_rank["after"], sumo_rank)
        taus.append(ta)
        print(f"{name:<12}Kendall's tau of the model's ranking against SUMO's: before {tb:+.2f}, after {ta:+.2f}")
        if line := separated_pairs(name, rows, shown, model_rank, args.test_seeds):
            print(line)
        by_seed = [[next((r["served"] for r in rows if r["scenario"] == name and r["policy"] == p and r["seed"] == s),
                         math.nan) for p in args.policies] for s in args.test_seeds]
        by_seed = [np.asarray(v) for v in by_seed]
        ok = np.all([np.isfinite(v) for v in by_seed], axis=0)
        if len(by_seed) >= 2 and ok.sum() > 1:
            split = [kendall_tau(a[ok], b[ok]) for i, a in enumerate(by_seed) for b in by_seed[i + 1:]]
            print(f"{name:<12}Kendall's tau of SUMO's ranking on one test seed against another (how far SUMO's own "
                  f"noise lets a ranking agree): {np.mean(split):+.2f}")
    if rows:
        r = max(rows, key=lambda r: abs(r["served_err_after"]))
        print(f"largest |served error| after calibration: {r['scenario']} {r['policy']} seed {r['seed']} "
              f"({r['served_err_after']:+.1%}; before {r['served_err_before']:+.1%})")
    if perfect:
        print(f"largest n_s TV a perfect zone-level model would show against one SUMO run (the policies placed three "
              f"ways): {max(perfect):.3f}")
    print(f"served_err_max_before={worst['before']:.3f} served_err_max_after={worst['after']:.3f} "
          f"ns_tv_after={max(tv_after) if tv_after else math.nan:.3f} "
          f"rank_tau_after={min(taus) if taus else math.nan:.2f}")
    return 0


if __name__ == "__main__":
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo  # noqa: F401  (its import prints a pyarrow version note)
    sys.exit(main())
