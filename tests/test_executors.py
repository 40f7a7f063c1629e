"""Executors: job order, bounded jobs in flight, errors carried back; Ray on a local 2-CPU instance."""

from __future__ import annotations

import numpy as np
import pytest

from maskattn.errors import MaskAttnError
from maskattn.recon.executors import RayExecutor, SequentialExecutor, executor_from


def _scaled(shared, job):
    if job == "bad":
        raise MaskAttnError("a good job", got="'bad'", fix="pass a number")
    return shared * job


def _slow_first(shared, job):
    import time

    time.sleep(0.5 if job == 0 else 0.0)  # the first job finishes last: order must still hold
    return job


def _marking(shared, job):
    import os

    shared.append(job)  # a worker that keeps its shared object sees its earlier jobs' marks
    return os.getpid(), list(shared)


class _Counting:
    def __init__(self, n):
        self.n, self.pulled = n, 0

    def __iter__(self):
        for i in range(self.n):
            self.pulled += 1
            yield i


def test_sequential_in_order_and_lazy():
    jobs = _Counting(5)
    it = SequentialExecutor().map(_scaled, 3, jobs)
    assert next(it) == 0 and jobs.pulled == 1
    assert list(it) == [3, 6, 9, 12]


def test_unknown_executor_refused():
    with pytest.raises(MaskAttnError, match="executor in"):
        executor_from("dask")


@pytest.fixture(scope="module")
def ray_executor():
    pytest.importorskip("ray", reason="pip install 'maskattn[ray]'")
    with RayExecutor(num_cpus=2, window=2) as ex:
        yield ex


def test_ray_same_results_in_job_order(ray_executor):
    shared = np.arange(4)
    got = list(ray_executor.map(_scaled, shared, range(5)))
    want = list(SequentialExecutor().map(_scaled, shared, range(5)))
    assert all(np.array_equal(a, b) for a, b in zip(got, want)) and len(got) == 5
    assert list(ray_executor.map(_slow_first, None, range(4))) == [0, 1, 2, 3]


def test_ray_workers_deserialise_the_shared_object_once_per_map(ray_executor):
    """Issue 35, defect 6: each task got a fresh unpickled copy of the shared reconstructor (and uploaded its
    weights again). Kept per worker, a worker's later tasks see the object its earlier ones used."""
    got = list(ray_executor.map(_marking, [], range(6)))
    by_worker: dict = {}
    for job, (pid, marks) in enumerate(got):
        assert marks[-1] == job
        by_worker.setdefault(pid, []).append(marks)
    assert any(len(runs) > 1 for runs in by_worker.values())  # 6 jobs on 2 CPUs: some worker ran several
    for runs in by_worker.values():
        assert sorted(map(len, runs)) == list(range(1, len(runs) + 1))  # one object, growing: never a fresh copy
    again = list(ray_executor.map(_marking, [], range(2)))  # twin: a new map gets its own new object
    assert all(len(marks) <= 2 for _, marks in again)


def test_ray_pulls_jobs_only_as_the_window_frees(ray_executor):
    jobs = _Counting(8)
    it = ray_executor.map(_scaled, 1, jobs)
    assert next(it) == 0
    assert jobs.pulled <= 2  # window=2: never the whole video's chunks at once
    assert list(it) == list(range(1, 8)) and jobs.pulled == 8


def test_ray_task_error_comes_back_as_maskattn_error(ray_executor):
    with pytest.raises(MaskAttnError, match="a good job; got 'bad'"):
        list(ray_executor.map(_scaled, 1, [1, "bad", 2]))


def test_ray_bad_options_refused():
    pytest.importorskip("ray")
    for kwargs in ({"cpus_per_task": 0}, {"gpus_per_task": -1}, {"window": 0}):
        with pytest.raises(MaskAttnError):
            RayExecutor(**kwargs)


def test_ray_already_connected_refuses_another_address(ray_executor):
    """With Ray initialised in this process, an address or a CPU count would be ignored: refused instead;
    without them the existing connection is used (the twin)."""
    with pytest.raises(MaskAttnError, match="not connected to Ray yet"):
        RayExecutor(address="ray://elsewhere:10001")
    with pytest.raises(MaskAttnError, match="not connected to Ray yet"):
        RayExecutor(num_cpus=1)
    with RayExecutor() as again:
        assert list(again.map(_scaled, 2, [1, 2])) == [2, 4]
    import ray

    assert ray.is_initialized()  # closing an executor that did not start Ray leaves it running
