"""`cdec-sumo calibrate SCENARIO --out DIR`: fit the count model's service to SUMO runs.

Runs the scenario in SUMO (through the bridge, as ``validate`` does) under exploration policies
and seeds, records per period and zone what the model needs (taxis arriving ``nhat``, requests,
passengers served by taxis of their own zone and of a neighbour zone, given up), fits the
calibrated service of :mod:`cdec_sumo.calibration` on the fit seeds and reports it on the others.

Writes to ``DIR``:

- ``calibration.toml``: the parameters; a scenario uses them with ``[calibration] file = ...``.
- ``observations.parquet``: one row per run, period and zone (policy, seed, period, zone,
  nhat, requests, own, cross, lost, moved (of nhat: taxis that moved there), out (taxis of the
  zone told to move away), sent_out and sent_in (moves out of and into the zone that the bridge
  sent; the others' taxis were busy all period), split = fit|test).
- ``fit_report.txt`` (also printed): per test run the served passengers of SUMO against the
  thesis model and the calibrated one, each given SUMO's own ``nhat`` and demand (one step);
  then per policy over whole episodes, each model run from the SUMO run's demand and ``n_s(0)``
  (``--episodes`` times), the policies in the order each puts them, Kendall's tau, and a
  warning where the policy the calibrated model puts first serves less in SUMO than SUMO's
  best on every test seed.
- ``fit.png``: predicted against observed served per zone and period, test runs.
- ``ride_times.parquet``: per zone pair, SUMO's rides (fit seeds): count, mean and median ride
  (pickup to drop-off) and mean wait (request to pickup) in seconds.
- ``move_times.parquet``: per zone pair, the bridge's repositioning moves (fit seeds): count,
  share that got to the target zone (a taxi may get a passenger or a new move first), mean and
  median duration in seconds of those that got there.
- ``runs/<policy>-<seed>.parquet``: each run's rows (and ``.rides.parquet``: its served
  passengers' waits and rides; ``.moves.parquet``: its moves), so that an interrupted
  calibration resumes. A checkpoint's runs are named ``<file stem>-<digest>`` (the first 10 hex
  digits of the file's SHA-256), so that a checkpoint trained again runs again.

Each SUMO run takes what one ``validate`` run takes (Luxembourg: ~2 minutes); ``--workers N``
runs N at once on a local Ray (``--address``: a Ray cluster), each SUMO in its own process.

Calibrating again with a learned policy among the exploration policies (the on-policy round,
README) takes a checkpoint trained on any calibration of the city; the scenario may name a
calibration already (its policies are made for it), but ``DIR`` may not be the folder that holds
that file, an input; ``--from`` that folder (one or more) takes the runs it keeps instead of
running them again (copied into ``DIR``, so that it holds every run its fit used).

``runs/city.json`` stamps a runs folder with a digest of what its SUMO runs depend on (network
files, zones, fleet, periods, demand, fares, costs, ``[sumo]``; not the calibration): a folder of
another city, demand or fleet is refused as ``--out`` or ``--from`` instead of fitted as this one.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from ..calibration import OFFERS
from ..errors import InputError
from ..parallel import add_parallel_args, map_jobs

DEFAULT_POLICIES = ("stay", "uniform", "greedy", "min-cost-flow", "mix0.3")
DEFAULT_FIT_SEEDS = (0, 1)
DEFAULT_TEST_SEEDS = (2,)
COLUMNS = ("nhat", "requests", "own", "cross", "lost", "moved", "out", "sent_out", "sent_in")
NATIVE_MAX_TAXIS = 500  # SUMO's own dispatch compares every idle taxi with every passenger (README)
SHORT_FLEET = 0.02  # below this share of requests left unserved by SUMO's best policy, the fleet is not short


def add_calibrate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario .toml or directory with a [network]")
    p.add_argument("--out", required=True, help="output folder (calibration.toml, fit report, runs)")
    p.add_argument("--policies", nargs="+", default=None,
                   help=f"exploration policies: stay|uniform|greedy|plus-one|min-cost-flow|oaa|mix<eps> "
                        f"(stay with 1-eps, uniform with eps)|a checkpoint path (its learned policy, trained on any calibration of this city)|"
                        f"sumo-native (fitted apart: the model's stand-in for SUMO's dispatch) (default "
                        f"{' '.join(DEFAULT_POLICIES)}, and sumo-native for fleets of at most {NATIVE_MAX_TAXIS} taxis)")
    p.add_argument("--from", dest="reuse", nargs="+", default=[], metavar="DIR",
                   help="earlier calibrations' --out folders: their SUMO runs (runs/) of the policies and seeds "
                        "asked for are copied into --out instead of run again (the on-policy round); "
                        "they are only read")
    p.add_argument("--fit-seeds", nargs="+", type=int, default=list(DEFAULT_FIT_SEEDS),
                   help=f"SUMO seeds the parameters are fitted on (default {' '.join(map(str, DEFAULT_FIT_SEEDS))})")
    p.add_argument("--test-seeds", nargs="+", type=int, default=list(DEFAULT_TEST_SEEDS),
                   help=f"SUMO seeds of the fit report, not used for fitting (default {' '.join(map(str, DEFAULT_TEST_SEEDS))})")
    p.add_argument("--episodes", type=int, default=16,
                   help="count-model episodes per test run for the whole-episode comparison (default 16)")
    p.add_argument("--fleet-stage", action="store_true",
                   help="also fit the fleet stage (the city's trips bounded by the fleet's time less its moves'; "
                        "kept where it pays for its parameters): experimental, see the README")
    p.add_argument("--offer", choices=("auto",) + OFFERS, default="auto",
                   help="how a zone's taxis serve its neighbour zones' passengers: its spare taxis offered in equal "
                        "shares to each neighbour, or by their unmet demand, or pooled (each zone's taxis split over it "
                        "and its neighbours by their passengers); auto (default): each fitted, the best kept")
    add_parallel_args(p)


def exploration_policy(name: str, scenario, domain):
    """A policy for ``name``: a registry name, ``mix<eps>`` or a checkpoint of this city, whichever
    calibration it was trained on (it only gathers data here: its moves read the counts, not the
    model's service); None for SUMO's own dispatch."""
    from ..policies import Mixture
    from ..registry import make_policy
    from .validate import NATIVE

    if name == NATIVE:
        return None
    if name.startswith("mix"):
        try:
            return Mixture(float(name[3:]))
        except ValueError:
            raise InputError("--policies", None, f"{name!r}: mix<eps> needs eps in [0, 1], e.g. mix0.3") from None
    if Path(name).suffix == ".pt" and Path(name).exists():  # trained on any calibration of this city, or none
        from ..learn.checkpoint import TRAINED_ON, load_policy

        return load_policy(name, scenario, domain, ignore=TRAINED_ON)
    if Path(name).suffix == ".pt" or name in ("stay", "uniform", "greedy", "plus-one", "min-cost-flow", "oaa"):
        return make_policy(name, scenario, domain)
    raise InputError("--policies", None, f"unknown policy {name!r}")


def modelled_served(scen, policy: str, setup, episodes: int, periods: int | None = None, act=None) -> float:
    """What the count model of ``scen`` (as its ``[calibration]`` makes it) says ``policy`` (an
    exploration policy's name, :func:`exploration_policy`; sumo-native: its stand-in, stay on the
    ``[native]`` service) serves from ``setup``'s demand and ``n_s(0)``, as ``validate`` compares:
    the mean over ``episodes`` episodes of the first ``periods`` periods (default all). ``act``:
    the policy, made already (a policy reads counts and demand, not the model's service)."""
    import dataclasses

    from ..domains.taxi import TaxiDomain
    from .validate import NATIVE, model_rollout, rollout_served

    native = policy == NATIVE
    dom = TaxiDomain(scen, native=native)
    if act is None:
        act = exploration_policy("stay" if native else policy, scen, dom)
    return rollout_served(dom, model_rollout(dataclasses.replace(setup, domain=dom), act, episodes), periods)


# ---------------------------------------------------------------------- one run's observations
def run_rows(domain, result, policy: str, seed: int) -> pd.DataFrame:
    """Per finished period and zone of one bridged SUMO run: nhat, requests, own, cross, lost,
    moved, and the moves: out (taxis told to move away), sent_out / sent_in (moves out of / into
    the zone that the bridge sent: a taxi busy at the period start makes its move once free, one
    busy all period not at all)."""
    h = result.periods_done
    Z = domain.n_zones
    zones = list(domain.scenario.zone_ids)
    n_sa = result.counts.n_sa[0, :h].astype(float)
    nhat = domain.incoming(n_sa) if h else np.zeros((0, Z))
    moved = nhat - n_sa[:, :Z, 0] if h else np.zeros((0, Z))  # of nhat: taxis that moved there
    out = n_sa[:, :Z, 1:].sum(-1) if h else np.zeros((0, Z))  # slots >= 1 move to another zone
    index = {z: i for i, z in enumerate(zones)}
    sent_out, sent_in = np.zeros((h, Z)), np.zeros((h, Z))
    mv = result.moves
    if mv is not None and len(mv):
        mv = mv[mv["period"] < h]
        np.add.at(sent_out, (mv["period"].to_numpy(int), mv["origin"].map(index).to_numpy(int)), 1.0)
        np.add.at(sent_in, (mv["period"].to_numpy(int), mv["target"].map(index).to_numpy(int)), 1.0)
    trips = result.trips
    trips = trips[trips["period"] < h]
    o = trips["origin"].map(index).to_numpy(int)
    t = trips["period"].to_numpy(int)
    served = (trips["status"] == "served").to_numpy()
    tz = trips["taxi_zone"].to_numpy(object) if "taxi_zone" in trips else np.full(len(trips), "", object)
    if served.any() and (tz[served] == "").all():  # SUMO's own dispatch: whose taxi is not known
        own, cross = served, np.zeros(len(trips), bool)  # (the fit uses own + cross only)
    else:
        own = served & (tz == trips["origin"].to_numpy(object))
        cross = served & ~own & (tz != "")
    lost = (trips["status"] == "lost").to_numpy()

    def grid(mask) -> np.ndarray:
        out = np.zeros((h, Z))
        np.add.at(out, (t[mask], o[mask]), 1.0)
        return out

    rows = {"nhat": nhat, "requests": grid(np.ones(len(trips), bool)), "own": grid(own), "cross": grid(cross),
            "lost": grid(lost), "moved": moved, "out": out, "sent_out": sent_out, "sent_in": sent_in}
    df = pd.DataFrame({"policy": policy, "seed": seed, "period": np.repeat(np.arange(h), Z),
                       "zone": np.tile(zones, h)})
    for k, v in rows.items():
        df[k] = v.ravel()
    return df


def ride_rows(domain, result, policy: str, seed: int) -> pd.DataFrame:
    """Per served passenger of the finished periods: zones, wait (request to pickup) and ride
    (pickup to drop-off) in seconds, of one SUMO run."""
    trips = result.trips
    trips = trips[(trips["period"] < result.periods_done) & (trips["status"] == "served")]
    return pd.DataFrame({"policy": policy, "seed": seed, "period": trips["period"].to_numpy(int),
                         "origin": trips["origin"].to_numpy(object), "destination": trips["destination"].to_numpy(object),
                         "wait_s": (trips["pickup_s"] - trips["request_s"]).to_numpy(float),
                         "ride_s": (trips["dropoff_s"] - trips["pickup_s"]).to_numpy(float)})


def move_rows(result, policy: str, seed: int) -> pd.DataFrame:
    """Every repositioning move of one SUMO run (the bridge's ``moves``): zones, period, duration."""
    mv = result.moves if result.moves is not None else pd.DataFrame(
        columns=["origin", "target", "period", "duration_s"])
    return pd.DataFrame({"policy": policy, "seed": seed, "period": mv["period"].to_numpy(int),
                         "origin": mv["origin"].to_numpy(object), "target": mv["target"].to_numpy(object),
                         "duration_s": mv["duration_s"].to_numpy(float)})


def move_times(moves: pd.DataFrame) -> pd.DataFrame:
    """Per zone pair: moves, the share that got there, mean and median duration (s) of those."""
    g = moves.groupby(["origin", "target"], sort=True)["duration_s"]
    return pd.DataFrame({"moves": g.size(), "arrived": g.count() / g.size(), "duration_s_mean": g.mean(),
                         "duration_s_median": g.median()}).reset_index()


def ride_times(rides: pd.DataFrame) -> pd.DataFrame:
    """Per zone pair: rides, mean and median ride and wait in seconds."""
    g = rides.groupby(["origin", "destination"], sort=True)
    return pd.DataFrame({"rides": g.size(), "ride_s_mean": g["ride_s"].mean(), "ride_s_median": g["ride_s"].median(),
                         "wait_s_mean": g["wait_s"].mean()}).reset_index()


def observations(df: pd.DataFrame, zones: list[str]):
    """The :class:`~cdec_sumo.calibration.Observations` of rows ``df`` (runs x periods x zones)."""
    from ..calibration import Observations

    Z = len(zones)
    df = df.sort_values(["policy", "seed", "period"], kind="stable")
    df = df.set_index(["policy", "seed", "period", "zone"]).unstack("zone")
    arrays = {k: df[k][zones].to_numpy(float) for k in COLUMNS if k in df.columns.get_level_values(0)}
    t = df.index.get_level_values("period").to_numpy(int)
    assert all(a.shape == (len(t), Z) for a in arrays.values())
    def known(k):  # runs kept before a column was recorded have none
        a = arrays.get(k)
        return None if a is None or np.isnan(a).any() else a

    nhat, moved = arrays["nhat"], known("moved")
    out, sent_out, sent_in = known("out"), known("sent_out"), known("sent_in")
    if moved is not None and out is not None and sent_out is not None and sent_in is not None:
        # The taxis there for the service: a move not made (its taxi busy all period) counts
        # nowhere (the count model's made, :func:`~cdec_sumo.calibration.fit_made`).
        nhat, moved = nhat - moved + sent_in, sent_in
    else:
        out = sent_out = None
    return Observations(t=t, nhat=nhat, d=arrays["requests"], own=arrays["own"], cross=arrays["cross"],
                        moved=moved, out=out, sent_out=sent_out)


# ---------------------------------------------------------------------- running
def one_run(name: str, seed: int, policy, setup) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, str]:
    """One exploration run in SUMO: its rows, rides and moves, and a note where SUMO stopped early."""
    from .validate import run_in_sumo

    with tempfile.TemporaryDirectory(prefix="cdec-calibrate-") as tmp:
        outcome = run_in_sumo(setup, name, Path(tmp), policy=policy, native=policy is None, write=False)
    res = outcome.result
    note = "" if res.status == "ok" else f"{res.status}: {res.message}"
    return (run_rows(setup.domain, res, name, seed), ride_rows(setup.domain, res, name, seed),
            move_rows(res, name, seed), note)


def checkpoint_tag(spec: str) -> str:
    """``-<first 10 hex digits of its SHA-256>`` for a checkpoint file, else "": in a kept run's
    name, so that a checkpoint trained again at the same path runs again."""
    if Path(spec).suffix != ".pt":
        return ""
    from ..scenario import file_digest

    return f"-{file_digest(Path(spec))[:10]}"


def policy_label(spec: str) -> str:
    """How a report names policy ``spec``: a checkpoint by its folder and file name (its path can
    fill a line; ``train`` writes every run's as ``<out>/checkpoint.pt``), any other policy as it is."""
    if Path(spec).suffix != ".pt":
        return spec
    folder = Path(spec).parent.name
    return f"{folder}/{Path(spec).name}" if folder else Path(spec).name


def run_file(runs_dir: Path, name: str, seed: int, kind: str = "") -> Path:
    """Where policy ``name``'s run of ``seed`` is kept (``kind``: "rides" or "moves" for those
    records): under the name itself, or for a checkpoint its file's stem and digest (a path
    makes no folders, :func:`checkpoint_tag`)."""
    stem = f"{Path(name).stem}{checkpoint_tag(name)}" if checkpoint_tag(name) else name
    return runs_dir / f"{stem}-{seed}{'.' + kind if kind else ''}.parquet"


RUNS_STAMP = "city.json"  # in a runs folder: the digest of the city its SUMO runs were made for


def runs_identity(scen) -> str:
    """The SHA-256 of what a SUMO run of ``scen`` depends on besides its policy and seed: the
    network's files, zones, fleet, periods, demand, fares and costs, initial counts and the
    ``[sumo]`` settings; not the name, the learning settings or the calibration (a policy made for
    a calibration is named by its checkpoint's digest, :func:`run_file`)."""
    import hashlib
    import json

    from ..scenario import file_digest

    h = hashlib.sha256()
    for key in ("fleet_size", "horizon", "period_s", "start_hour", "max_var", "demand_sampling"):
        h.update(f"{key}={getattr(scen, key)!r};".encode())
    h.update(json.dumps([list(scen.zone_ids), [list(map(int, n)) for n in scen.neighbors], scen.sumo],
                        sort_keys=True, default=str).encode())
    for key in ("initial", "demand_mean", "sigma", "fare", "move_cost", "time_s", "dist_km"):
        a = np.ascontiguousarray(np.asarray(getattr(scen, key), float))
        h.update(f"{key}{a.shape};".encode() + a.tobytes())
    for key in sorted(scen.network):
        path = Path(scen.network[key])
        h.update(f"{key}=".encode() + (file_digest(path).encode() if path.is_file() else b"-"))
    return h.hexdigest()


def check_runs(runs_dir: Path, identity: str, flag: str) -> None:
    """Refuse a runs folder kept for another city (its :data:`RUNS_STAMP` differs from
    ``identity``): its runs would be fitted as this city's. A folder without one (kept before
    stamps) is taken as it is."""
    import json

    stamp = runs_dir / RUNS_STAMP
    if not stamp.exists():
        return
    try:
        kept = json.loads(stamp.read_text()).get("identity")
    except (OSError, ValueError, AttributeError):
        raise InputError(flag, None, f"{stamp} cannot be read: not the JSON cdec-sumo calibrate writes") from None
    if kept != identity:
        raise InputError(flag, None, f"{runs_dir} holds SUMO runs of another city, demand, fleet or [sumo] settings "
                                     f"({stamp} differs): they would be fitted as this scenario's; use another folder")


def collect(scen, policies: list[str], seeds: list[int], runs_dir: Path, workers: int = 1,
            address: str | None = None, progress: bool = True, reuse: tuple[Path, ...] = (),
            flag: str = "--out", identity: str | None = None) -> pd.DataFrame:
    """Every (policy, seed) run's rows, from ``runs_dir`` where a run is there already, else
    copied from the first runs folder of ``reuse`` (earlier calibrations' ``runs/``, read only)
    that has it, else run in SUMO. Every folder must hold runs of this city (:func:`check_runs`;
    ``flag`` names ``runs_dir`` in the error, ``--from`` the others); ``runs_dir`` is stamped.
    ``identity``: the scenario's :func:`runs_identity`, where the caller has it already."""
    import json
    import shutil

    from ..outputs import atomic_write, write_table
    from .validate import prepare

    identity = identity or runs_identity(scen)
    for folder in reuse:
        check_runs(Path(folder), identity, "--from")
    check_runs(runs_dir, identity, flag)
    runs_dir.mkdir(parents=True, exist_ok=True)
    if not (runs_dir / RUNS_STAMP).exists():
        atomic_write(runs_dir / RUNS_STAMP, lambda tmp: Path(tmp).write_text(
            json.dumps({"identity": identity, "scenario": scen.name, "source": str(scen.source)}, indent=1) + "\n"))
    setups = {s: prepare(scen, s) for s in seeds}
    todo, frames = [], []
    for seed in seeds:
        for name in policies:
            path = run_file(runs_dir, name, seed)
            kept = next((Path(f) for f in reuse if run_file(Path(f), name, seed).exists()), None)
            if not path.exists() and kept is not None:
                for kind in ("rides", "moves", ""):  # the rows last: their presence marks the run done
                    if (src := run_file(kept, name, seed, kind)).exists():
                        atomic_write(run_file(runs_dir, name, seed, kind), lambda tmp, src=src: shutil.copyfile(src, tmp))
            if path.exists():
                frames.append(pd.read_parquet(path))
                continue
            todo.append((name, seed, exploration_policy(name, scen, setups[seed].domain), setups[seed]))
    for i, (rows, rides, moves, note) in map_jobs(one_run, todo, workers=min(workers, len(todo)), address=address,
                                           label=f"calibrate {scen.name}", progress=progress):
        name, seed = todo[i][:2]
        if note:
            print(f"  {name} seed {seed}: {note} (its finished periods are used)", flush=True)
        write_table(rides, run_file(runs_dir, name, seed, "rides"))
        write_table(moves, run_file(runs_dir, name, seed, "moves"))
        write_table(rows, run_file(runs_dir, name, seed))  # last: its presence marks the run done
        frames.append(rows)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def collected(kind: str, policies: list[str], seeds: list[int], runs_dir: Path) -> pd.DataFrame:
    """The ``kind`` ("rides" or "moves") records of the runs :func:`collect` kept (runs kept
    before they were recorded have none)."""
    parts = [pd.read_parquet(p) for seed in seeds for name in policies
             if (p := run_file(runs_dir, name, seed, kind)).exists()]
    columns = {"rides": ["policy", "seed", "period", "origin", "destination", "wait_s", "ride_s"],
               "moves": ["policy", "seed", "period", "origin", "target", "duration_s"]}[kind]
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=columns)


def fit_scenario(rows: pd.DataFrame, scen, progress: bool = True, fleet: bool = False, offer: str | None = None):
    """The calibration of scenario ``scen``'s bridged runs in ``rows``, with a ``native`` one
    fitted to the runs of SUMO's own dispatch where there are any. Where the bridge dispatches
    within a zone only (``[sumo] dispatch_scope = "zone"``) no passenger gets a taxi of another
    zone, and ``beta`` is 0. ``fleet``: the bridged part tries the fleet stage too; ``offer``: its
    neighbours' stage (None: each, the best kept; the native part's is "equal": fitted on one
    seed and tested on the other, the demand offer erred more on SUMO's dispatch, on grid9 602
    against 370 one way, on grid4-event 17242 against 7093, though it fitted its own seed better)."""
    from tqdm import tqdm

    from ..calibration import fit, fit_sweeps, neighbour_shares
    from .runner import SumoSettings
    from .validate import NATIVE

    zones = list(scen.zone_ids)
    W = neighbour_shares(scen.neighbors, len(zones))
    neighbours = SumoSettings.from_scenario(scen).dispatch_scope == "neighbours"
    bridged, native = rows[rows["policy"] != NATIVE], rows[rows["policy"] == NATIVE]
    if bridged.empty:
        raise InputError("--policies", None, "needs at least one policy besides sumo-native")
    obs = observations(bridged, zones)
    obs_native = None if native.empty else observations(native, zones)
    sweeps = fit_sweeps(obs, fleet=fleet, offer=offer) + (0 if obs_native is None else
                                                          fit_sweeps(obs_native, citywide=True, offer="equal"))
    with tqdm(total=sweeps, desc="fit", unit="sweep", leave=False, disable=not progress) as bar:
        cal = fit(obs, scen.horizon, W if neighbours else np.zeros_like(W), zones, progress=bar.update, fleet=fleet,
                  offer=offer if neighbours else "equal")
        if not neighbours:
            cal.beta = np.zeros(len(zones))  # (with no neighbours' offer, any beta served the same)
        if obs_native is not None:  # it matches city-wide
            cal.native = fit(obs_native, scen.horizon, W, zones, citywide=True, progress=bar.update, offer="equal")
    return cal


# ---------------------------------------------------------------------- report
def fit_report(cal, test: pd.DataFrame, zones: list[str], W: np.ndarray) -> tuple[str, dict]:
    """Served passengers per test run: SUMO, the thesis model and the calibrated one, and the
    share of them driven by taxis of another zone (SUMO's, the calibrated model's: its service
    and who drives it, :func:`~cdec_sumo.calibration.drivers`)."""
    from ..calibration import Calibration, drivers, predict

    thesis = Calibration.thesis(zones, len(cal.kappa))
    w = max([14] + [len(policy_label(p)) for p in test["policy"].unique()])
    lines = [f"{'policy':>{w}} {'seed':>4} {'served':>8} {'thesis':>8} {'err':>7} {'calibrated':>10} {'err':>7}"
             f" {'cross SUMO':>10} {'calibrated':>10}"]
    worst = {"thesis": 0.0, "calibrated": 0.0}
    from .validate import NATIVE

    for (policy, seed), df in test.groupby(["policy", "seed"], sort=True):
        obs = observations(df, zones)
        sumo = float((obs.own + obs.cross).sum())
        a = float(predict(thesis, obs, W).served.sum())
        model = cal.native if policy == NATIVE and cal.native else cal
        sv = predict(model, obs, W)
        b = float(sv.served.sum())
        cross_s = float(obs.cross.sum()) / sumo if sumo and policy != NATIVE else math.nan  # (native: not known)
        trips, _ = drivers(obs.nhat, sv, W, model.open_to())  # who drives them: [R, Z(n), Z(z)]
        across = float(trips.sum() - np.trace(trips, axis1=-2, axis2=-1).sum())
        cross_m = max(across, 0.0) / b if b else math.nan
        ea, eb = (a - sumo) / sumo if sumo else math.nan, (b - sumo) / sumo if sumo else math.nan
        worst["thesis"] = max(worst["thesis"], abs(ea))
        worst["calibrated"] = max(worst["calibrated"], abs(eb))
        lines.append(f"{policy_label(policy):>{w}} {seed:>4d} {sumo:>8.0f} {a:>8.0f} {ea:>+7.1%} {b:>10.0f} {eb:>+7.1%}"
                     + "".join(f" {'-' if math.isnan(v) else format(v, '.1%'):>10}" for v in (cross_s, cross_m)))
    lines.append(f"largest |error|: thesis model {worst['thesis']:.1%}, calibrated {worst['calibrated']:.1%}")
    return "\n".join(lines), worst


def ranking_report(scen, cal_path: Path, test: pd.DataFrame, episodes: int) -> tuple[str, dict]:
    """Whole episodes of the test runs: each policy's served passengers in SUMO, in the thesis
    model and in the calibrated one, each model run from the SUMO run's demand and ``n_s(0)``
    (``validate``'s comparison, ``episodes`` times, over the periods SUMO finished), and whether
    the calibrated model ranks the policies as SUMO does (Kendall's tau of the means over the
    test seeds). One-step errors (:func:`fit_report`) can be small while whole episodes drift,
    and a learner trusts the model's ranking: where the policy the calibrated model puts first
    serves fewer passengers in SUMO than SUMO's best on every test seed, the report warns (a
    policy learned on the model may lose to that one in SUMO); a tie is no warning. SUMO's own dispatch runs
    against its stand-in: stay on the ``[native]`` service."""
    import dataclasses

    from ..stats import kendall_tau
    from .validate import NATIVE, prepare

    models = {"thesis": dataclasses.replace(scen, calibration=None),  # (the scenario may name an older fit)
              "calibrated": dataclasses.replace(scen, calibration=cal_path)}
    served: dict[str, dict[str, list[float]]] = {}
    setups = {}
    for (policy, seed), df in test.groupby(["policy", "seed"], sort=True):
        h = int(df["period"].max()) + 1
        if seed not in setups:  # demand, n_s(0) (and the network's check): once per seed
            setups[seed] = prepare(scen, int(seed))
        setup = setups[seed]
        native = policy == NATIVE
        row = served.setdefault(policy, {"sumo": [], "thesis": [], "calibrated": []})
        row["sumo"].append(float((df["own"] + df["cross"]).sum()))
        act = exploration_policy("stay" if native else policy, scen, setup.domain)
        for side, model in models.items():
            row[side].append(modelled_served(model, policy, setup, episodes, h, act))
    names = list(served)
    mean = {side: np.array([np.mean(served[n][side]) for n in names]) for side in ("sumo", "thesis", "calibrated")}
    w = max([14] + [len(policy_label(n)) for n in names])
    lines = [f"{'policy':>{w}} {'SUMO':>8} {'thesis':>8} {'err':>7} {'calibrated':>10} {'err':>7}"]
    for k, n in enumerate(names):
        s0, a, b = mean["sumo"][k], mean["thesis"][k], mean["calibrated"][k]
        lines.append(f"{policy_label(n):>{w}} {s0:>8.0f} {a:>8.0f} {(a - s0) / s0 if s0 else math.nan:>+7.1%} "
                     f"{b:>10.0f} {(b - s0) / s0 if s0 else math.nan:>+7.1%}")
    tau = {side: kendall_tau(mean[side], mean["sumo"]) for side in ("thesis", "calibrated")}
    order = {side: [names[k] for k in np.argsort(-mean[side], kind="stable")] for side in mean}
    out = {"tau_thesis": tau["thesis"], "tau_calibrated": tau["calibrated"],
           "best_sumo": order["sumo"][0], "best_calibrated": order["calibrated"][0]}
    if len(names) > 1:
        def shown(v: float) -> str:
            return "n/a (SUMO serves as many under every policy)" if math.isnan(v) else f"{v:+.2f}"

        def ranked(side: str) -> str:  # most served first; "=" between policies that serve as many
            values = {n: round(float(mean[side][names.index(n)])) for n in order[side]}
            text = policy_label(order[side][0])
            for prev, n in zip(order[side], order[side][1:]):
                text += (" = " if values[n] == values[prev] else ", ") + policy_label(n)
            return text

        lines.append(f"most served first: SUMO {ranked('sumo')}; calibrated model "
                     f"{ranked('calibrated')}; Kendall's tau against SUMO: thesis model "
                     f"{shown(tau['thesis'])}, calibrated {shown(tau['calibrated'])}")
        top, mine = out["best_sumo"], out["best_calibrated"]
        a, b = np.array(served[top]["sumo"]), np.array(served[mine]["sumo"])
        if top != mine and len(a) == len(b) and (a > b).all():  # SUMO's best serves more on every test seed
            gap = a.sum() / b.sum() - 1.0 if b.sum() else math.inf
            top_, mine_ = policy_label(top), policy_label(mine)
            lines.append(f"warning: the calibrated model ranks {mine_} first, SUMO {top_} ({gap:+.1%} served in SUMO "
                         f"against {mine_}): a policy learned on this model may lose to {top_} in SUMO; validate "
                         f"it there against {top_} (and add test seeds: with few, SUMO's own ranking is noisy)")
    if "requests" in test and len(names):
        lines += headroom_lines(test, served, order["sumo"][0])
    return "\n".join(lines), out


def headroom_lines(test: pd.DataFrame, served: dict, best: str) -> list[str]:
    """What any policy can still gain in SUMO: the requests SUMO's best policy ``best`` leaves
    unserved on the test seeds; where that is under :data:`SHORT_FLEET` of them, a note that the
    fleet is not short (a learned policy then has nothing to win but move costs)."""
    asked = float(test[test["policy"] == best]["requests"].sum())
    got = float(np.sum(served[best]["sumo"]))
    if asked <= 0:
        return []
    left = asked - got
    best = policy_label(best)
    lines = [f"headroom: SUMO's best, {best}, leaves {left:.0f} of {asked:.0f} requests unserved on the test seeds "
             f"({left / asked:.1%}): the most any policy can serve beyond it"]
    if left < SHORT_FLEET * asked:
        stay = float(np.sum(served["stay"]["sumo"])) / asked if "stay" in served else 0.0
        why = (f"the fleet is not short here (even stay serves {stay:.1%} of the requests in SUMO)"
               if stay >= 1 - SHORT_FLEET else f"{best} serves {got / asked:.1%} of the requests in SUMO")
        lines.append(f"note: {why}, so no policy can serve many more passengers than {best}, only save move "
                     f"costs; for a scenario where repositioning can win, raise [demand] trips_per_period or "
                     f"lower fleet_size, and calibrate again")
    return lines


def fit_plot(cal, test: pd.DataFrame, zones: list[str], W: np.ndarray, path: Path) -> None:
    """Predicted against observed served passengers per zone and period, the test runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..calibration import Calibration, predict

    from .validate import NATIVE

    test = test[test["policy"] != NATIVE]  # the bridged runs (their parameters)
    if test.empty:
        return
    obs = observations(test, zones)
    seen = (obs.own + obs.cross).ravel()
    thesis = Calibration.thesis(zones, len(cal.kappa))
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    top = max(1.0, float(seen.max()) * 1.05)
    ax.plot([0, top], [0, top], color="0.6", lw=1)
    ax.scatter(seen, predict(thesis, obs, W).served.ravel(), s=8, alpha=0.5, label="thesis model")
    ax.scatter(seen, predict(cal, obs, W).served.ravel(), s=8, alpha=0.5, label="calibrated")
    ax.set_xlabel("served in SUMO (zone, period)")
    ax.set_ylabel("served by the model, given SUMO's nhat and demand")
    ax.set_title("cdec-sumo calibrate: test seeds")
    ax.legend()
    fig.tight_layout()
    from ..outputs import atomic_write

    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    plt.close(fig)


# ---------------------------------------------------------------------- command
def run_calibrate(args) -> int:
    from ..calibration import neighbour_shares, requests_per_period, save_calibration
    from ..outputs import make_out_dir, write_table
    from ..scenario import load_scenario
    from .commands import _preflight

    if args.workers < 1:
        raise InputError("--workers", None, f"must be at least 1 (got {args.workers})")
    for flag, seeds in (("--fit-seeds", args.fit_seeds), ("--test-seeds", args.test_seeds)):
        if any(s < 0 for s in seeds):
            raise InputError(flag, None, "seeds are non-negative integers")
    if set(args.fit_seeds) & set(args.test_seeds):
        raise InputError("--test-seeds", None, "must differ from --fit-seeds (the report is on unseen seeds)")
    scen = load_scenario(args.scenario)
    _preflight(scen, args.scenario, "calibrate")
    zones = list(scen.zone_ids)
    if args.policies is None:
        from .validate import NATIVE

        args.policies = list(DEFAULT_POLICIES) + ([NATIVE] if scen.fleet_size <= NATIVE_MAX_TAXIS else [])
    from ..domains.taxi import TaxiDomain

    dom = TaxiDomain(scen)
    for name in args.policies:  # bad names fail before any SUMO run
        exploration_policy(name, scen, dom)
    own = Path(scen.calibration).resolve() if scen.calibration is not None else None
    if own is not None and (Path(args.out) / "calibration.toml").resolve() == own:
        raise InputError("--out", None, f"{args.out} holds {own}, the calibration the scenario names: fitting again "
                                        f"would overwrite it (and a policy trained on it would no longer load); "
                                        f"write to another folder (--from {args.out} reuses its SUMO runs)")
    reuse = []
    for folder in args.reuse:
        if not (Path(folder) / "runs").is_dir():
            raise InputError("--from", None, f"{folder} has no runs/ folder: not an --out folder of cdec-sumo calibrate")
        if Path(folder).resolve() == Path(args.out).resolve():
            raise InputError("--from", None, f"{folder} is --out itself (its runs are reused anyway)")
        reuse.append(Path(folder) / "runs")
    identity = runs_identity(scen)  # another city's runs are refused before anything is written
    for folder in reuse:
        check_runs(folder, identity, "--from")
    check_runs(Path(args.out) / "runs", identity, "--out")
    out = make_out_dir(args.out)
    seeds = list(dict.fromkeys(list(args.fit_seeds) + list(args.test_seeds)))
    rows = collect(scen, list(args.policies), seeds, out / "runs", workers=args.workers, address=args.address,
                   progress=not args.no_progress, reuse=tuple(reuse), identity=identity)
    rows = rows[rows["policy"].isin(args.policies) & rows["seed"].isin(seeds)]
    rows["split"] = np.where(rows["seed"].isin(args.fit_seeds), "fit", "test")
    write_table(rows, out / "observations.parquet")
    W = neighbour_shares(scen.neighbors, len(zones))
    fit_rows = rows[rows["split"] == "fit"]
    if fit_rows.empty:
        raise InputError("calibrate", None, "no finished SUMO period to fit on")
    cal = fit_scenario(fit_rows, scen, progress=not args.no_progress, fleet=args.fleet_stage,
                       offer=None if args.offer == "auto" else args.offer)
    cal.meta.update({"scenario": scen.name, "policies": list(args.policies), "fit_seeds": list(args.fit_seeds),
                     "test_seeds": list(args.test_seeds), "period_s": float(scen.period_s),
                     "start_hour": float(scen.start_hour), "fleet_size": int(scen.fleet_size),
                     "requests_per_period": round(requests_per_period(scen.demand_mean), 3)})
    save_calibration(cal, out / "calibration.toml")
    test = rows[rows["split"] == "test"]
    head = (f"{scen.name}: calibrated on {fit_rows.groupby(['policy', 'seed']).ngroups} SUMO runs "
            f"(policies {', '.join(args.policies)}; seeds {' '.join(map(str, args.fit_seeds))}); "
            f"kappa {cal.kappa.min():.2f}..{cal.kappa.max():.2f} trips per taxi and period, "
            f"beta {cal.beta.min():.2f}..{cal.beta.max():.2f}, rho {cal.rho:.2f} (a mover's share of a stayer's capacity), "
            f"sharpness {cal.sharpness:g} (inf: service saturates abruptly), smooth {cal.smooth} (the capacity that "
            f"saturates smoothly: all, or only the taxis that moved in), offer {cal.offer} (how a zone's taxis serve its "
            f"neighbours: spare taxis in equal shares or by their unmet demand, or pooled over zone and neighbours)"
            + ("" if cal.made is None else f", made {cal.made.min():.2f}..{cal.made.max():.2f} (the share of "
               f"a zone's moves that taxis make; the others are busy all period)")
            + ("" if cal.explored is None else f", explored {cal.explored.min():.0f}..{cal.explored.max():.0f} taxis "
               f"(the most a zone had in the fit runs: the model credits no capacity to more; a policy that crowds "
               f"a zone beyond it is told so only by its own runs, the on-policy round)")
            + ("" if not args.fleet_stage else
               "; no fleet stage (it did not lower the error enough to pay for its parameters)" if cal.fleet() is None
               else f"; fleet stage: the city serves at most {cal.fleet_trips:.2f} trips per taxi there and period, "
                    f"less {cal.move_time:.2f} of a period ({cal.move_time * scen.period_s:.0f} s) per move made "
                    f"(sharpness {cal.fleet_sharpness:g})"))
    text = [head]
    rides = collected("rides", list(args.policies), list(args.fit_seeds), out / "runs")
    if len(rides):
        write_table(ride_times(rides), out / "ride_times.parquet")
        long = float((rides["ride_s"] > scen.period_s).mean())
        busy = float((rides["ride_s"] + rides["wait_s"] > scen.period_s).mean())  # a taxi's pickup drive is in the wait
        text.append(f"rides in SUMO (fit seeds, {len(rides)} passengers): median wait {rides['wait_s'].median():.0f} s, "
                    f"median ride {rides['ride_s'].median():.0f} s; longer than a period of {scen.period_s:.0f} s: "
                    f"{long:.1%} of rides, {busy:.1%} of waits + rides (the taxi's drive to the passenger is in "
                    f"the wait) (per zone pair: ride_times.parquet; a large share wants [busy] max_periods >= 1)")
    moves = collected("moves", list(args.policies), list(args.fit_seeds), out / "runs")
    if len(moves):
        write_table(move_times(moves), out / "move_times.parquet")
        got = moves["duration_s"].dropna()
        within = float((got < scen.period_s).sum() / len(moves))
        text.append(f"moves in SUMO (fit seeds, {len(moves)} moves): {len(got) / len(moves):.1%} got to their "
                    f"target zone (the others got a passenger or a new move first), median "
                    f"{got.median():.0f} s; {within:.1%} within a period of {scen.period_s:.0f} s "
                    f"(per zone pair: move_times.parquet)")
    if not test.empty:
        report, _ = fit_report(cal, test, zones, W)
        text += [f"served per test run (seeds {' '.join(map(str, args.test_seeds))}; model given SUMO's nhat "
                 f"(the taxis there: a move not made counts nowhere) "
                 f"and demand; err = (model - SUMO) / SUMO):", report]
        fit_plot(cal, test, zones, W, out / "fit.png")
        ranks, _ = ranking_report(scen, out / "calibration.toml", test, args.episodes)
        text += [f"served per policy over whole episodes (test seeds; each model run {args.episodes} times from "
                 f"SUMO's demand and n_s(0), as validate does; mean over the seeds):", ranks]
    rel = Path(out / "calibration.toml").resolve()
    text.append(f"use it: add to {scen.source}\n[calibration]\nfile = \"{rel}\"" if own is None else
                f"use it: in {scen.source}, replace the [calibration] file {own} (what its policies were trained "
                f"on, and what ran them here) with\n[calibration]\nfile = \"{rel}\"\nand train again")
    from ..outputs import atomic_write

    atomic_write(out / "fit_report.txt", lambda tmp: Path(tmp).write_text("\n".join(text) + "\n"))
    print("\n".join(text))
    print(f"outputs: {out}")
    return 0


__all__ = ["add_calibrate_args", "run_calibrate", "run_rows", "ride_rows", "ride_times", "observations", "collect",
           "collected", "move_rows", "move_times", "exploration_policy", "run_file", "checkpoint_tag", "policy_label",
           "fit_scenario", "modelled_served", "runs_identity", "check_runs", "DEFAULT_POLICIES", "NATIVE_MAX_TAXIS"]
