"""Where chunk inference runs: in this process (``SequentialExecutor``) or as Ray tasks (``RayExecutor``).

An executor maps ``fn(shared, job)`` over jobs and yields the results **in job order**. ``shared`` is
sent once (Ray: one object in the object store, e.g. the reconstructor with its weights); jobs are
pulled from their iterator only while fewer than ``window`` are in flight, so a long video never has
more than a few chunks' frames and outputs in memory, on the driver or in the object store. Results
come back to the driver, which writes every file itself: workers need no access to the run folder,
and a run on a cluster writes the same files, byte for byte, as the sequential run.

Example::

    >>> ex = SequentialExecutor()
    >>> list(ex.map(lambda shared, job: shared * job, 10, iter([1, 2, 3])))
    [10, 20, 30]

With Ray (``pip install 'maskattn[ray]'``)::

    ex = RayExecutor()                              # a local Ray instance on this machine's CPUs
    ex = RayExecutor(address="ray://head:10001")    # an existing cluster (or address="auto" on its nodes)
"""

from __future__ import annotations

import itertools
import os
from collections import deque
from typing import Any, Callable, Iterable, Iterator

from maskattn.errors import MaskAttnError

__all__ = ["SequentialExecutor", "RayExecutor", "executor_from", "EXECUTORS"]

EXECUTORS = ("sequential", "ray")
_MAPS = itertools.count()


class SequentialExecutor:
    """Run every job here, one after the other (the default)."""

    name = "sequential"

    def map(self, fn: Callable[[Any, Any], Any], shared: Any, jobs: Iterable) -> Iterator:
        for job in jobs:
            yield fn(shared, job)

    def describe(self) -> dict:
        return {"executor": self.name}

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_WORKER_SHARED: dict = {}  # in a Ray worker process: map token -> its shared object, deserialised once


def _task(fn, token, boxed, job, threads):
    """What a Ray worker runs: ``fn`` with torch's thread count pinned to the CPUs the task holds.

    ``boxed`` holds the shared object's ref inside a list, so that Ray does not resolve it for every task: the
    worker fetches it once per map (``token``) and keeps it, as ``SequentialExecutor`` keeps its one object.
    Resolved per task, each chunk unpickled a fresh CPU copy of the model and uploaded all its weights to the GPU
    again; kept, the model ``Placement.prepare`` moved stays where it was moved."""
    shared = _WORKER_SHARED.get(token, _WORKER_SHARED)
    if shared is _WORKER_SHARED:
        import ray

        _WORKER_SHARED.clear()  # an earlier map's object (its model, its GPU memory) is let go first
        shared = _WORKER_SHARED[token] = ray.get(boxed[0])
    try:
        import torch

        torch.set_num_threads(max(1, int(threads)))
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return fn(shared, job)


class RayExecutor:
    """Run jobs as Ray tasks: a local instance (``address=None``), or an existing cluster.

    ``cpus_per_task`` / ``gpus_per_task`` are the Ray resources each chunk asks for (``gpus_per_task``
    ``None``: 1 when the shared reconstructor's ``placement`` is CUDA — or, without one, its model sits on
    a CUDA device — else 0; Ray sets each task's ``CUDA_VISIBLE_DEVICES`` to the GPU it assigned, so the
    task's ``cuda`` is that GPU); ``window``: the
    most jobs in flight (default: twice the cluster's slots, at least 2); ``num_cpus``: the CPUs of a
    *local* instance (default: all); both are refused when this process is already connected to Ray
    (that connection is used, never silently another). A failed task is retried ``retries`` times, then its error is
    raised here with the chunk it belongs to. The instance is shut down on ``close()`` only if this
    executor started it.
    """

    name = "ray"

    def __init__(self, address: str | None = None, *, cpus_per_task: float = 1, gpus_per_task: float | None = None,
                 window: int | None = None, num_cpus: int | None = None, retries: int = 1):
        try:
            import ray
        except ImportError as err:
            raise MaskAttnError("the ray package for --executor ray", got="not importable",
                                fix="pip install 'maskattn[ray]' (or run without --executor ray)") from err
        if not cpus_per_task > 0:
            raise MaskAttnError("cpus_per_task > 0 (the CPUs each chunk task holds)", got=repr(cpus_per_task))
        if gpus_per_task is not None and gpus_per_task < 0:
            raise MaskAttnError("gpus_per_task >= 0", got=repr(gpus_per_task))
        if window is not None and window < 1:
            raise MaskAttnError("window >= 1 (jobs in flight)", got=repr(window))
        self._ray = ray
        self.address, self.cpus_per_task, self.gpus_per_task = address, cpus_per_task, gpus_per_task
        self.retries, self._window = int(retries), window
        self._started = False
        if ray.is_initialized() and (address is not None or num_cpus is not None):
            raise MaskAttnError("address / num_cpus only when this process is not connected to Ray yet",
                                got=f"address={address!r}, num_cpus={num_cpus!r} with Ray already initialised here",
                                fix="leave them out to use the connection already made, or ray.shutdown() first")
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
            if address is None:
                kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
            else:
                _check_answers(address)
                kwargs["address"] = address
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise MaskAttnError("a reachable Ray cluster" if address else "a local Ray instance",
                                    got=f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}",
                                    fix="check --address (ray://HOST:10001, or 'auto' on a cluster node), "
                                        "or leave it out for a local instance") from err
            self._started = True

    def _slots(self, gpus: float) -> int:
        res = self._ray.cluster_resources()
        slots = int(res.get("CPU", 1) // self.cpus_per_task)
        if gpus:
            slots = min(slots, int(res.get("GPU", 0) // gpus))
            if slots < 1:
                raise MaskAttnError(f"a Ray cluster with GPUs ({gpus} per chunk task)", got=f"resources {res}",
                                    fix="start Ray on GPU nodes, or pass --gpus-per-task 0 for a CPU model")
        return max(1, slots)

    @staticmethod
    def _wants_gpu(shared) -> bool:
        for obj in shared if isinstance(shared, (tuple, list)) else (shared,):
            placement = getattr(obj, "placement", None)  # maskattn.recon.device: where the task will run it
            if placement is not None and hasattr(placement, "type"):
                return placement.type == "cuda"
            model = getattr(obj, "model", None)
            params = getattr(model, "parameters", None)
            if callable(params):
                try:
                    return next(params()).device.type == "cuda"
                except StopIteration:
                    return False
        return False

    def map(self, fn: Callable[[Any, Any], Any], shared: Any, jobs: Iterable) -> Iterator:
        ray = self._ray
        gpus = self.gpus_per_task if self.gpus_per_task is not None else (1.0 if self._wants_gpu(shared) else 0.0)
        window = self._window or max(2, 2 * self._slots(gpus))
        remote = ray.remote(_task).options(num_cpus=self.cpus_per_task, num_gpus=gpus, max_retries=self.retries)
        shared_ref = ray.put(shared)
        token = f"{os.getpid()}:{id(self)}:{next(_MAPS)}"  # this map's shared object, for the workers' cache
        threads = max(1, int(self.cpus_per_task))
        pending: deque = deque()
        jobs = iter(jobs)
        try:
            for job in jobs:
                pending.append(remote.remote(fn, token, [shared_ref], job, threads))
                if len(pending) >= window:
                    yield self._get(pending.popleft())
            while pending:
                yield self._get(pending.popleft())
        finally:
            for ref in pending:  # an error or an abandoned iterator: nothing keeps running for it
                ray.cancel(ref, force=True)

    def _get(self, ref):
        try:
            return self._ray.get(ref)
        except self._ray.exceptions.RayTaskError as err:
            cause = err.as_instanceof_cause() if hasattr(err, "as_instanceof_cause") else err
            if isinstance(cause, MaskAttnError):
                raise MaskAttnError(cause.expected, got=cause.got, fix=cause.fix) from err
            raise

    def describe(self) -> dict:
        res = self._ray.cluster_resources()
        return {"executor": self.name, "address": self.address or "local", "cpus_per_task": self.cpus_per_task,
                "gpus_per_task": self.gpus_per_task, "cluster": {k: res[k] for k in ("CPU", "GPU") if k in res}}

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def executor_from(name: str, **options):
    """``"sequential"`` or ``"ray"`` (with ``RayExecutor``'s options) as an executor."""
    if name == "sequential":
        return SequentialExecutor()
    if name == "ray":
        return RayExecutor(**options)
    raise MaskAttnError(f"an executor in {EXECUTORS}", got=repr(name))


ANSWER_TIMEOUT = 10.0  # seconds a cluster address gets to accept a connection before it is refused


_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # + empty SETTINGS
_ADDRESS_FIX = ("start the cluster (ray start --head), check HOST:PORT (ray://HOST:10001), or leave --address out "
                "for a local instance")


def _check_answers(address: str, timeout: float = ANSWER_TIMEOUT) -> None:
    """Refuse a Ray address that is not ``auto`` / ``local`` and not ``[ray://]HOST:PORT`` with a port in 1..65535,
    or whose ``HOST:PORT`` does not answer as a Ray endpoint within ``timeout`` seconds in all: ``ray.init`` would
    otherwise retry it for minutes, or hang on a listener that never answers.

    Both Ray's client port (``ray://``) and its GCS port speak gRPC, that is HTTP/2: a server's first frame after
    the client's connection preface is a SETTINGS frame (RFC 9113, 3.4). A listener that says nothing within the
    time left, closes, or answers anything else (an HTTP/1 server, junk) is refused."""
    import socket
    import time
    from urllib.parse import urlsplit

    if address in ("auto", "local"):
        return
    parsed = urlsplit(address if "://" in address else f"ray://{address}")
    try:
        host, port = parsed.hostname, parsed.port
    except ValueError:  # a port that is not a number, or out of range
        host, port = None, None
    if parsed.scheme not in ("ray", "") or not host or port is None or not 1 <= port <= 65535:
        raise MaskAttnError("--address as auto, or [ray://]HOST:PORT with a port in 1..65535", got=repr(address),
                            fix="e.g. ray://head:10001 (Ray client) or head:6379 (on a cluster node), or leave "
                                "--address out for a local instance")
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, port), timeout=timeout) as conn:
            conn.sendall(_H2_PREFACE)
            head = b""
            while len(head) < 9:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise socket.timeout("timed out")
                conn.settimeout(left)
                part = conn.recv(9 - len(head))
                if not part:
                    break
                head += part
    except OSError as err:
        raise MaskAttnError("a Ray cluster that answers at --address", got=f"{address}: {err or 'no answer'} "
                            f"(tried for up to {timeout:g} s)", fix=_ADDRESS_FIX) from err
    if len(head) < 9 or head[3] != 0x4 or int.from_bytes(head[5:9], "big") & 0x7FFFFFFF != 0:
        got = "closed the connection without a word" if not head else f"answered {head[:9]!r}, not gRPC (HTTP/2)"
        raise MaskAttnError("a Ray cluster that answers at --address (gRPC over HTTP/2)", got=f"{address}: {got}",
                            fix=_ADDRESS_FIX)
