"""`cdec-sumo simulate`: run a policy on the abstract count model and write its outputs.

Outputs in ``--out``: ``counts_sas.parquet`` (long ``n_sas`` table: episode, period, zone,
action, next_zone, count), ``counts_s.parquet`` (``n_s`` incl. the state after the horizon),
``kpis.parquet`` / ``kpis.csv`` (per episode and period: requests, served, unserved, revenue,
move_cost, qos_penalty, objective), ``summary.json`` and ``manifest.json``. Episodes run in
batches; every finished batch is committed as one part of each Parquet table, rows appended to
the CSV and the manifest rewritten last (:class:`~cdec_sumo.outputs.BatchTables`), so Ctrl-C
keeps every finished batch and all files agree on which those are.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .counts import CountTable
from .domain import Domain
from .outputs import BatchTables, sigint_deferred
from .sampler import Rollout, sample_episodes
from .stats import t_halfwidth

KPI_COLUMNS = ("requests", "served", "unserved", "revenue", "move_cost", "qos_penalty", "objective")  # taxis'
TABLES = ("counts_sas.parquet", "counts_s.parquet", "kpis.parquet")
CSV = {"kpis.csv": "kpis.parquet"}
SUMMARY = "summary.json"


def kpi_table(domain: Domain, rollout: Rollout, episode_offset: int = 0) -> pd.DataFrame:
    """Per-(episode, period) KPIs of a rollout as a DataFrame."""
    B, H = rollout.counts.batch, rollout.counts.horizon
    cols: dict[str, list] = {k: [] for k in domain.kpi_names}
    for t in range(H):
        k = domain.period_kpis(rollout.counts.n_sa[:, t], rollout.demand[:, t], t)
        for name in domain.kpi_names:
            cols[name].append(k[name])
    df = pd.DataFrame({name: np.stack(v, 1).ravel() for name, v in cols.items()})
    df.insert(0, "period", np.tile(np.arange(H), B))
    df.insert(0, "episode", np.repeat(np.arange(B) + episode_offset, H))
    return df


def summarise(kpis: pd.DataFrame) -> pd.DataFrame:
    """Per-episode totals -> mean, 95% CI half-width (t quantile) per KPI."""
    per_ep = episode_totals(kpis)
    n = len(per_ep)
    mean = per_ep.mean()
    ci = pd.Series(t_halfwidth(per_ep.to_numpy(float)), index=per_ep.columns) if n > 1 else per_ep.mean() * np.nan
    return pd.DataFrame({"mean": mean, "ci95": ci})


def format_summary(summary: pd.DataFrame) -> str:
    lines = [f"{'kpi (per episode)':<20}{'mean':>14}{'± 95% CI':>14}"]
    for name, row in summary.iterrows():
        ci = "" if np.isnan(row["ci95"]) else f"{row['ci95']:.4g}"
        lines.append(f"{name:<20}{row['mean']:>14.6g}{ci:>14}")
    return "\n".join(lines)


@dataclass
class SimulationResult:
    kpis: pd.DataFrame
    counts: list[CountTable]
    rollouts: list[Rollout]
    interrupted: bool = False  # Ctrl-C: the result holds the batches finished before it

    @property
    def episodes(self) -> int:
        return sum(c.batch for c in self.counts)


def open_outputs(out: Path, meta: dict) -> BatchTables:
    """The output set of a simulate run in ``out`` (an earlier run's files there are removed)."""
    return BatchTables(out, TABLES, CSV, {"command": "simulate", **meta, "episodes": 0}, extra_files=(SUMMARY,))


def run_simulation(domain: Domain, policy, episodes: int, seed: int, out: BatchTables | None = None,
                   batch: int = 16, progress: bool = True, on_batch=None, keep: bool = True,
                   label: str = "simulate") -> SimulationResult:
    """Sample ``episodes`` episodes in batches; commit every batch to ``out`` when it is set.

    The one per-episode loop of the project (``simulate``, ``evaluate``, the learners' and the
    benchmarks' evaluations). ``keep=False`` keeps only the KPIs (the count tables of a batch
    are reused for the next, and ``on_batch(rollout, episode_offset)`` sees each before that).
    Ctrl-C stops after the batch being committed; the result then holds the finished batches.
    """
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    rollouts: list[Rollout] = []
    kpis: list[pd.DataFrame] = []
    done = 0
    interrupted = False
    table = None
    bar = tqdm(total=episodes, unit="ep", desc=f"{label} {getattr(policy, 'name', 'policy')}",
               disable=not progress, leave=False)
    try:
        while done < episodes:
            b = min(batch, episodes - done)
            ro = sample_episodes(domain, policy, b, rng, out=None if keep or b != batch else table,
                                 transitions=keep or out is not None)  # n_sas only where kept or written
            table = ro.counts
            k = kpi_table(domain, ro, done)
            frames = {"kpis.parquet": k}
            if out is not None:
                for name, level in (("counts_sas.parquet", "sas"), ("counts_s.parquet", "s")):
                    df = ro.counts.to_long(level, domain.state_labels, domain.action_labels)
                    df["episode"] += done
                    frames[name] = df
            with sigint_deferred():  # a batch is in the result exactly when it is in the files
                if out is not None:
                    out.append(frames, episodes=b)
                if keep:
                    rollouts.append(ro)
                kpis.append(k)
            if on_batch is not None:
                on_batch(ro, done)
            done += b
            bar.update(b)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    frame = pd.concat(kpis, ignore_index=True) if kpis else pd.DataFrame(columns=["episode", "period", *domain.kpi_names])
    return SimulationResult(frame, [r.counts for r in rollouts], rollouts, interrupted)


def episode_totals(kpis: pd.DataFrame) -> pd.DataFrame:
    """Per-episode sums of the period KPIs, and ``served_rate`` (served / requests) where there
    are those (taxis)."""
    per_ep = kpis.groupby("episode")[[c for c in kpis.columns if c not in ("episode", "period")]].sum()
    if "served" in per_ep and "requests" in per_ep:
        per_ep["served_rate"] = per_ep["served"] / per_ep["requests"].where(per_ep["requests"] > 0)
    return per_ep
