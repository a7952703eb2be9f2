"""Tests for cdec_sumo.parallel: the same results serially and on a real local Ray, a cache that
resumes, and a job's error raised as itself."""

from __future__ import annotations

import os

import pytest

from cdec_sumo.parallel import job_name, map_jobs, ray_wanted, run_jobs


def draw(seed: int, n: int) -> dict:
    import numpy as np

    return {"seed": seed, "pid": os.getpid(), "values": np.random.default_rng(seed).integers(0, 1000, n).tolist()}


def fail(x: int) -> dict:
    if x == 2:
        raise ValueError(f"job {x} is broken")
    return {"x": x}


def test_ray_gives_the_serial_results_from_other_processes(local_ray):
    jobs = [(s, 5) for s in range(6)]
    serial = run_jobs(draw, jobs)
    on_ray = run_jobs(draw, jobs, workers=2)
    assert [r["values"] for r in on_ray] == [r["values"] for r in serial]
    assert {r["pid"] for r in serial} == {os.getpid()}
    assert os.getpid() not in {r["pid"] for r in on_ray}


def test_cache_keeps_each_job_and_a_rerun_resumes(tmp_path):
    jobs = [(s, 3) for s in range(4)]
    first = run_jobs(draw, jobs, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{job_name(j)}.json" for j in jobs]
    (tmp_path / f"{job_name(jobs[1])}.json").unlink()
    calls = []

    def counted(seed, n):
        calls.append(seed)
        return draw(seed, n)

    again = run_jobs(counted, jobs, tmp_path)
    assert calls == [1]  # only the missing one ran
    assert [r["values"] for r in again] == [r["values"] for r in first]


def test_a_failing_job_raises_its_own_error_serially_and_on_ray(local_ray):
    with pytest.raises(ValueError, match="job 2 is broken"):
        list(map_jobs(fail, [(x,) for x in range(4)]))
    with pytest.raises(ValueError, match="job 2 is broken"):
        list(map_jobs(fail, [(x,) for x in range(4)], workers=2))


def test_ray_only_when_asked(monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert not ray_wanted(1) and ray_wanted(2) and ray_wanted(1, "ray://head:10001")
    monkeypatch.setenv("RAY_ADDRESS", "auto")
    assert ray_wanted(1)
