"""Run controllers in RL4AMOD's macro (zonal) simulator, imported from the peer's own checkout.

RL4AMOD (StanfordASL, MIT licence) is never copied into this repository: :func:`load_peer` puts
a checkout of it on ``sys.path`` and imports its ``src`` package (``Scenario``/``AMoD`` from
``src/envs/sim/macro_env.py``, the baselines in ``src/algos/``, ``solveRebFlow``).

- :func:`make_env` builds a city exactly as the peer's ``testing.py::setup_macro`` does: the
  city's ``demand_ratio``, ``json_hr``, ``beta`` and ``test_tstep`` (3 where the city has none;
  ``testing.py`` would raise ``KeyError`` there) from ``calibrated_parameters.json``; ``seed``,
  ``max_steps`` and ``time_horizon`` from ``src/config/simulator/macro.yaml``; ``cplexpath`` is
  ``'None'``, which selects the free PuLP/CBC solver, and then nothing is written to disk.
- :func:`run_episode` is the peer's ``BaseAlgorithm.test`` loop for one episode
  (``np.random.seed(seed + episode)`` before ``env.reset()``, so every controller sees the same
  demand draws), and ``MPC.test``'s loop for ``mpc``.
- A controller is one of :data:`PEER_CONTROLLERS` or a callable ``desired(env) -> {region: int}``
  (see :func:`desired_controller`): its target distribution of idle vehicles is realised by the
  peer's own ``solveRebFlow(env, directory, desired, 'None')``; :func:`identity_desired` is the
  example, and it must reproduce ``no_rebalancing`` (:func:`self_check`). The peer's ``random``
  baseline (:data:`EXTRA_CONTROLLERS`) can be run too.

``mpc``: the peer's ``MPC`` class shells out to CPLEX's ``oplrun`` whatever ``cplexpath`` is (it
has no PuLP path), so :class:`PulpMPC` solves the peer's own model ``src/cplex_mod/MPC.mod``
(oracle demand, horizon ``time_horizon``), translated here to PuLP/CBC, with the data the peer's
``MPC.MPC_exact`` builds; its episodes follow ``MPC.test`` (``reset_old``, then ``pax_step`` with
MPC's passenger flows and ``reb_step`` with its rebalancing flows, 19 steps of 20).
"""

from __future__ import annotations

import contextlib
import gzip
import importlib
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Mapping

import numpy as np

CITIES = (
    "nyc_brooklyn", "nyc_man_north", "nyc_man_middle", "nyc_man_south", "chicago",
    "washington_dc", "san_francisco", "porto", "rome", "shenzhen_baoan",
    "shenzhen_downtown_east", "shenzhen_downtown_west", "shenzhen_north",
)
PEER_CONTROLLERS = ("no_rebalancing", "equal_distribution", "plus_one", "mpc")
EXTRA_CONTROLLERS = ("random",)  # the peer's Dirichlet-random targets (its "no control" file is one)
DEFAULT_TSTEP = 3  # minutes per step where calibrated_parameters.json gives no test_tstep
CPLEXPATH = "None"  # the peer's switch to PuLP/CBC

# The peer files this adapter imports or reads, relative to the checkout.
PEER_FILES = (
    "src/envs/sim/macro_env.py", "src/algos/base.py", "src/algos/no_reb.py", "src/algos/ed.py",
    "src/algos/plus_one.py", "src/algos/reb_flow_solver.py", "src/misc/utils.py",
    "src/algos/random.py", "src/config/simulator/macro.yaml",
)
DATA_DIR = "src/envs/data/macro"

Desired = Callable[[object], Mapping[int, int]]
"""``desired(env) -> {region: vehicles}``: where the idle vehicles should be after rebalancing."""


class PeerError(RuntimeError):
    """The peer checkout is missing, incomplete, or cannot be imported."""


@dataclass
class Peer:
    """An imported RL4AMOD checkout: its modules and settings."""

    root: Path
    commit: str
    data_files: dict[str, Path]  # file name in src/envs/data/macro -> readable JSON path
    calibrated: dict
    sim_cfg: dict  # src/config/simulator/macro.yaml
    macro_env: object
    algos: dict  # controller name -> class
    solve_reb_flow: Callable
    data_fallback: Path | None = None  # gzipped copies of the data files
    data_cache: Path | None = None  # where those are unzipped


@dataclass
class EpisodeResult:
    """One episode's totals, as the peer's test loop sums them (dollars), plus trips and time."""

    reward: float  # served-demand profit minus rebalancing cost
    served_demand: float  # the peer's "served demand": profit of served trips (price - beta * time)
    served_trips: float  # passengers matched to vehicles (sum of info['served_demand'] per step)
    rebalancing_cost: float
    wall_s: float


def _is_lfs_pointer(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(40).startswith(b"version https://git-lfs")


def _data_file(root: Path, name: str, fallback: Path | None, cache: Path | None) -> Path | None:
    """The peer's data file ``name``; if absent or an LFS pointer, a gunzipped ``fallback`` copy."""
    path = root / DATA_DIR / name
    if path.is_file() and not _is_lfs_pointer(path):
        return path
    gz = fallback / f"{name}.gz" if fallback else None
    if gz is None or cache is None or not gz.is_file():
        return None
    out = cache / name
    if not out.is_file():
        cache.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".tmp")
        tmp.write_bytes(gzip.decompress(gz.read_bytes()))
        os.replace(tmp, out)
    return out


def _git_commit(root: Path) -> str:
    """The checkout's HEAD commit, or ``unknown`` (also for a copy that is not a git work tree)."""
    if not (root / ".git").exists():
        return "unknown"
    try:
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


_loaded: Peer | None = None


def load_peer(root: str | os.PathLike, cities=CITIES, data_fallback: str | os.PathLike | None = None,
              data_cache: str | os.PathLike | None = None) -> Peer:
    """Import the RL4AMOD checkout at ``root`` (once per process) and check its files for ``cities``.

    Data files that are missing or Git LFS pointers are taken from ``data_fallback`` (gzipped
    copies, ``<name>.gz``), unzipped into ``data_cache``. Raises :class:`PeerError` with a one-line
    message when the checkout is unusable.
    """
    global _loaded
    root = Path(root).expanduser().resolve()
    if _loaded is not None:
        if _loaded.root != root:
            raise PeerError(f"a peer checkout is already imported from {_loaded.root}")
    else:
        if not root.is_dir():
            raise PeerError(f"--peer {root}: no such directory")
        missing = [f for f in PEER_FILES if not (root / f).is_file()]
        if missing:
            raise PeerError(f"--peer {root}: not an RL4AMOD checkout (missing {', '.join(missing)})")
        clash = sys.modules.get("src")
        if clash is not None and Path(getattr(clash, "__file__", "") or "").resolve().parent.parent != root:
            raise PeerError(f"another package named 'src' is already imported ({clash})")
        _prepare_traci()
        sys.path.insert(0, str(root))
        try:
            macro_env = importlib.import_module("src.envs.sim.macro_env")
            algos = {
                "no_rebalancing": importlib.import_module("src.algos.no_reb").NoRebalanceBaseline,
                "equal_distribution": importlib.import_module("src.algos.ed").EqualDistribution,
                "plus_one": importlib.import_module("src.algos.plus_one").PlusOneBaseline,
            }
            algos["random"] = importlib.import_module("src.algos.random").RandomBaseline
            solve = importlib.import_module("src.algos.reb_flow_solver").solveRebFlow
        except ImportError as e:
            raise PeerError(f"cannot import the peer's code from {root}: {e}") from None
        import yaml

        sim_cfg = yaml.safe_load((root / "src/config/simulator/macro.yaml").read_text())
        _loaded = Peer(root, _git_commit(root), {}, {}, sim_cfg, macro_env, algos, solve)
    peer = _loaded
    fallback = peer.data_fallback = Path(data_fallback) if data_fallback else None
    peer.data_cache = Path(data_cache) if data_cache else None
    for name in ["calibrated_parameters.json"] + [f"scenario_{c}.json" for c in cities]:
        if name not in peer.data_files:
            path = _data_file(root, name, fallback, peer.data_cache)
            if path is None:
                raise PeerError(f"--peer {root}: {DATA_DIR}/{name} is missing or an LFS pointer"
                                + (f" and {fallback}/{name}.gz is absent" if fallback else ""))
            peer.data_files[name] = path
    if not peer.calibrated:
        peer.calibrated = json.loads(peer.data_files["calibrated_parameters.json"].read_text())
    unknown = [c for c in cities if c not in peer.calibrated]
    if unknown:
        raise PeerError(f"no calibrated parameters for {', '.join(unknown)}")
    return peer


def _prepare_traci() -> None:
    """Make ``import traci`` (done by the peer's ``base.py``/``MPC.py``) work.

    The eclipse-sumo wheels install ``traci`` as a package; otherwise SUMO's ``tools`` directory
    (``$SUMO_HOME/tools`` or the ``sumo`` wheel's) goes on ``sys.path``.
    """
    if importlib.util.find_spec("traci") is not None:
        return
    home = os.environ.get("SUMO_HOME")
    if home is None:
        with contextlib.suppress(ImportError):
            import sumo

            home = sumo.SUMO_HOME
    if home is not None:
        sys.path.append(os.path.join(home, "tools"))


def no_control_performance(peer: Peer, city: str) -> dict | None:
    """The peer's saved ``<city>_no_control_performance.json`` (k$, rounded), if it has one."""
    path = _data_file(peer.root, f"{city}_no_control_performance.json", peer.data_fallback,
                      peer.data_cache)
    return None if path is None else json.loads(path.read_text())


def city_params(peer: Peer, city: str) -> dict:
    """``demand_ratio``, ``json_hr``, ``beta`` and ``test_tstep`` for ``city``, as the peer calibrated them."""
    p = dict(peer.calibrated[city])
    p.setdefault("test_tstep", DEFAULT_TSTEP)
    return p


def make_env(peer: Peer, city: str, controller_name: str, seed: int | None = None):
    """The peer's ``AMoD`` for ``city``, built as ``setup_macro`` builds it (PuLP solvers)."""
    cfg = peer.sim_cfg
    seed = cfg["seed"] if seed is None else seed
    p = city_params(peer, city)
    sim = SimpleNamespace(**{**cfg, "city": city, "seed": seed, "cplexpath": CPLEXPATH,
                             "directory": f"{controller_name}/{city}"})
    scenario = peer.macro_env.Scenario(
        json_file=str(peer.data_files[f"scenario_{city}.json"]),
        demand_ratio=p["demand_ratio"], json_hr=p["json_hr"], sd=seed,
        json_tstep=p["test_tstep"], tf=cfg["max_steps"],
    )
    return peer.macro_env.AMoD(scenario, cfg=sim, beta=p["beta"])


def available(env) -> dict[int, int]:
    """Idle vehicles per region after this step's passenger matching (what rebalancing may move)."""
    return {n: int(env.acc[n][env.time + 1]) for n in env.region}


def identity_desired(env) -> dict[int, int]:
    """Example ``desired``: keep every idle vehicle where it is (must equal ``no_rebalancing``)."""
    return available(env)


class DesiredController:
    """A ``desired(env)`` callable as a peer controller: ``solveRebFlow`` realises its target."""

    def __init__(self, peer: Peer, desired: Desired, directory: str = "desired"):
        self.solve_reb_flow = peer.solve_reb_flow
        self.desired = desired
        self.directory = directory

    def select_action(self, env) -> list[float]:
        """Rebalancing flow per ``env.edges`` reaching ``desired(env)`` at least rebalancing time."""
        target = {int(n): v for n, v in self.desired(env).items()}
        have = available(env)
        if set(target) != set(have):
            raise ValueError(f"desired(env) must give every region {sorted(have)}, got {sorted(target)}")
        bad = {n: v for n, v in target.items() if v != int(v) or v < 0}
        if bad:
            raise ValueError(f"desired(env) must give non-negative integers, got {bad}")
        if sum(target.values()) > sum(have.values()):
            raise ValueError(f"desired(env) asks for {sum(target.values())} vehicles, "
                             f"only {sum(have.values())} are idle")
        action = self.solve_reb_flow(env, self.directory, target, CPLEXPATH)
        if action is None:
            raise RuntimeError(f"solveRebFlow found no rebalancing for {target} from {have}")
        return action


class PeerSAC:
    """The peer's trained SAC (its GNN actor; ``ckpt/SAC_<city>_best.pth``) as a ``desired(env)``.

    The checkpoint is read with ``torch.load(..., weights_only=True)`` (its state dicts only,
    nothing unpickled) into the peer's own ``SAC`` built from ``src/config/model/sac.yaml``; the
    action is its deterministic actor's distribution over regions times the idle vehicles, as
    its ``SAC.test`` turns it into a target (``int(a_i * sum acc)``).
    """

    def __init__(self, peer: Peer, city: str, path: str | os.PathLike):
        import torch
        import yaml

        raw = yaml.safe_load((peer.root / "src/config/model/sac.yaml").read_text())

        def number(v):  # PyYAML reads "1e-3" as a string (YAML 1.1); omegaconf, which the peer uses, does not
            try:
                return float(v) if isinstance(v, str) else v
            except ValueError:
                return v

        cfg = SimpleNamespace(**{k: number(v) for k, v in raw.items()})
        cfg.cplexpath, cfg.directory = CPLEXPATH, f"sac/{city}"
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, ValueError) as err:
            raise PeerError(f"{path}: not a loadable SAC checkpoint ({str(err).splitlines()[0]})") from None
        sac = importlib.import_module("src.algos.sac")
        torch.manual_seed(0)
        self.model = sac.SAC(env=make_env(peer, city, "sac"), input_size=cfg.input_size, cfg=cfg, parser=None,
                             device=torch.device("cpu"))
        self.model.load_state_dict(state["model"])
        self.model.eval()
        self.peer, self.city = peer, city
        self._env = self._parser = None

    def __call__(self, env) -> dict[int, int]:
        if env is not self._env:
            self._env = env
            self._parser = self.peer.macro_env.GNNParser(env, T=self.peer.sim_cfg["time_horizon"],
                                                         json_file=str(self.peer.data_files[f"scenario_{self.city}.json"]))
        a = self.model.select_action(self._parser.parse_obs(env.obs), deterministic=True)
        idle = sum(available(env).values())
        return {n: int(a[i] * idle) for i, n in enumerate(env.region)}


def desired_controller(peer: Peer, desired: Desired, directory: str = "desired") -> DesiredController:
    """Wrap ``desired(env) -> {region: int}`` as a controller for :func:`run_episode`."""
    return DesiredController(peer, desired, directory)


class PulpMPC:
    """The peer's MPC model (``src/cplex_mod/MPC.mod``, oracle demand) solved with PuLP/CBC.

    Per step the LP plans passenger and rebalancing flows over ``T`` steps from the current
    vehicles, known future arrivals and the realised demand, and the first step is applied.
    """

    def __init__(self, T: int):
        self.T = T

    def flows(self, env) -> tuple[list[float], list[float]]:
        """Passenger and rebalancing flows per ``env.edges`` for step ``env.time``."""
        import pulp

        t0, T, beta = env.time, self.T, env.beta
        times = range(t0, t0 + T)
        edges = list(env.edges)
        tt = {(i, j): env.rebTime[i, j][t0] for i, j in edges}
        demand = {(i, j, t): (env.demand[i, j][t], env.demandTime[i, j][t], env.price[i, j][t])
                  for i, j in env.demand for t in times if env.demand[i, j][t] > 1e-3}
        regions = list(env.acc)
        m = pulp.LpProblem("MPC", pulp.LpMaximize)
        dflow = {k: pulp.LpVariable(f"d_{k[0]}_{k[1]}_{k[2]}", 0, v[0]) for k, v in demand.items()}
        rflow = {(i, j, t): pulp.LpVariable(f"r_{i}_{j}_{t}", 0) for i, j in edges for t in times}
        acc = {(n, t): pulp.LpVariable(f"a_{n}_{t}", 0) for n in regions for t in range(t0, t0 + T + 1)}
        m += (pulp.lpSum(x * (demand[k][2] - beta * demand[k][1]) for k, x in dflow.items())
              - beta * pulp.lpSum(x * tt[i, j] for (i, j, _), x in rflow.items()))
        out, arrive = defaultdict(list), defaultdict(list)
        for (i, j, t), x in dflow.items():
            out[i, t].append(x)
            arrive[j, t + demand[i, j, t][1]].append(x)
        for (i, j, t), x in rflow.items():
            out[i, t].append(x)
            arrive[j, t + tt[i, j]].append(x)
        for n in regions:
            m += acc[n, t0] == env.acc[n][t0]
            for t in times:
                m += acc[n, t + 1] == (acc[n, t] - pulp.lpSum(out[n, t]) + pulp.lpSum(arrive[n, t])
                                       + env.dacc[n][t])
                m += pulp.lpSum(out[n, t]) <= acc[n, t]
        status = m.solve(pulp.PULP_CBC_CMD(msg=False))
        if pulp.LpStatus[status] != "Optimal":
            raise RuntimeError(f"MPC LP at t={t0}: {pulp.LpStatus[status]}")
        pax, reb = [], []
        for i, j in edges:
            d = dflow[i, j, t0].value() if (i, j, t0) in dflow else 0.0
            r = rflow[i, j, t0].value()
            keep = d > 1e-3 or r > 1e-3  # MPC.mod writes only these flows
            pax.append(d if keep else 0)
            reb.append(r if keep else 0)
        return pax, reb


def make_controller(peer: Peer, city: str, controller: str | Desired):
    """A controller object for ``city``: a peer baseline, :class:`PulpMPC`, or a ``desired`` callable."""
    if callable(controller):
        return desired_controller(peer, controller, f"desired/{city}")
    if controller == "mpc":
        return PulpMPC(peer.sim_cfg["time_horizon"])
    if controller not in peer.algos:
        raise ValueError(f"unknown controller {controller!r}; "
                         f"choose from {PEER_CONTROLLERS + EXTRA_CONTROLLERS}")
    return peer.algos[controller](cplexpath=CPLEXPATH, directory=f"{controller}/{city}",
                                  T=peer.sim_cfg["time_horizon"], policy_name=controller)


def run_episode(env, controller, episode_seed: int) -> EpisodeResult:
    """One episode of ``controller`` on ``env`` with ``np.random.seed(episode_seed)`` before reset.

    The sums are those of the peer's ``BaseAlgorithm.test`` (``MPC.test`` for :class:`PulpMPC`);
    ``served_trips`` adds the env's per-step ``info['served_demand']``, matched passengers.
    """
    t_start = time.perf_counter()
    np.random.seed(episode_seed)
    reward = served = trips = cost = 0.0
    done = False
    if isinstance(controller, PulpMPC):
        env.reset_old()
        while not done:
            pax, reb = controller.flows(env)
            _, pax_reward, _, info = env.pax_step(paxAction=pax, CPLEXPATH=CPLEXPATH)
            trips += info["served_demand"]
            _, reb_reward, done, info = env.reb_step(reb)
            reward += pax_reward + reb_reward
            served += info["profit"]
            cost += info["rebalancing_cost"]
    else:
        _, rew = env.reset()
        reward += rew
        served += rew
        trips += env.info["served_demand"]
        while not done:
            _, rew, done, info = env.step(reb_action=controller.select_action(env))
            reward += rew
            served += info["profit"]
            cost += info["rebalancing_cost"]
            trips += env.info["served_demand"]
    return EpisodeResult(reward, served, trips, cost, time.perf_counter() - t_start)


def run_controller(peer: Peer, city: str, controller: str | Desired, episodes: int = 10,
                   seed: int | None = None, on_episode: Callable[[EpisodeResult], None] | None = None,
                   ) -> list[EpisodeResult]:
    """``episodes`` episodes of ``controller`` on a fresh env of ``city``, episode k seeded ``seed + k``.

    ``seed`` defaults to the peer's (``macro.yaml``: 10); the same seeds for every controller give
    common random numbers. ``controller`` is a name in :data:`PEER_CONTROLLERS` or a callable
    ``desired(env) -> {region: int}``. ``random`` samples from torch, which the peer leaves
    unseeded; here torch is seeded with ``seed`` first, so its runs repeat.
    """
    seed = peer.sim_cfg["seed"] if seed is None else seed
    if controller == "random":
        import torch

        torch.manual_seed(seed)
    name = controller if isinstance(controller, str) else "desired"
    env = make_env(peer, city, name, seed)
    ctrl = make_controller(peer, city, controller)
    results = []
    for k in range(episodes):
        results.append(run_episode(env, ctrl, seed + k))
        if on_episode is not None:
            on_episode(results[-1])
    return results


@contextlib.contextmanager
def _in_empty_dir():
    """Run the block in a fresh temporary cwd; yield a function listing what it wrote there."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as d:
        os.chdir(d)
        try:
            yield lambda: sorted(os.listdir(d))
        finally:
            os.chdir(old)


def self_check(peer: Peer, city: str = "nyc_brooklyn", episodes: int = 3) -> list[str]:
    """Check the adapter on ``city``; return the lines of its report, raise AssertionError on failure.

    1. :func:`identity_desired` through the callable hook equals ``no_rebalancing`` exactly, per
       episode, in every metric (and neither rebalances).
    2. ``served_trips`` (per-step ``info['served_demand']``) is a trip count: a whole number, the
       env's own ``servedDemand`` summed over pairs and steps, at most the requests of its steps.
    3. The runs write nothing into the working directory (no ``saved_files/`` with PuLP).
    """
    lines = []
    seed = peer.sim_cfg["seed"]
    with _in_empty_dir() as written:
        envs = {name: make_env(peer, city, name, seed) for name in ("no_rebalancing", "desired")}
        ctrls = {"no_rebalancing": make_controller(peer, city, "no_rebalancing"),
                 "desired": make_controller(peer, city, identity_desired)}
        for k in range(episodes):
            res = {}
            for name, env in envs.items():
                r = res[name] = run_episode(env, ctrls[name], seed + k)
                matched = sum(sum(v.values()) for v in env.servedDemand.values())
                requests = sum(d for v in env.demand.values() for t, d in v.items() if t <= env.time)
                assert math.isclose(r.served_trips, matched, abs_tol=1e-6), (name, r.served_trips, matched)
                assert abs(r.served_trips - round(r.served_trips)) < 1e-6, (name, r.served_trips)
                assert r.served_trips <= requests + 1e-6, (name, r.served_trips, requests)
            base, ident = (asdict(res[n]) for n in ("no_rebalancing", "desired"))
            del base["wall_s"], ident["wall_s"]
            assert ident == base, f"episode {k}: identity {ident} != no_rebalancing {base}"
            assert base["rebalancing_cost"] == 0, base
            lines.append(f"episode {k} (seed {seed + k}): identity == no_rebalancing: reward "
                         f"{base['reward']:.2f}, served demand {base['served_demand']:.2f}, "
                         f"{base['served_trips']:.0f} of {requests:.0f} requests served, "
                         f"rebalancing cost {base['rebalancing_cost']:.2f}")
        assert not written(), f"the peer wrote {written()} into the working directory"
    lines.append("served_trips = sum of the env's servedDemand (whole trips); nothing written to cwd")
    return lines
