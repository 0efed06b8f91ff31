"""Where shard tasks run: in this process, a pool of forked worker processes, or a Ray cluster.

Local workers are forked after the run's OSM extract is parsed and every log's frames are read, so
each inherits them (copy-on-write) instead of reading them again; the shard tasks of all logs share one
pool. On Ray (extra ``ray``), each shard is one Ray task (retried by Ray where its worker process or node
dies); each worker process keeps a log's sources between tasks. Either way a worker builds a log's sources once and keeps them while that log's shards
come. Results come back as they finish; which shard a frame lands in never depends on the number or kind
of workers.
"""

from __future__ import annotations

import multiprocessing
import os
from typing import Any, Callable, Iterator, Sequence, TypeVar

from priorkit.errors import ConfigError

__all__ = ["run_tasks", "run_on_ray", "default_workers"]

T = TypeVar("T")
R = TypeVar("R")


def default_workers() -> int:
    """The number of CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def run_tasks(fn: Callable[[T], R], tasks: Sequence[T], workers: int = 1) -> Iterator[R]:
    """Run ``fn`` over ``tasks``; yields results in completion order.

    ``workers <= 1`` (or a single task) runs in this process. Otherwise a pool of ``workers`` forked
    processes runs them; ``fn`` must catch its own errors and return them as values.
    """
    if not tasks:
        return
    if workers <= 1 or len(tasks) == 1 or "fork" not in multiprocessing.get_all_start_methods():
        for task in tasks:
            yield fn(task)
        return
    import cv2

    ctx = multiprocessing.get_context("fork")
    # One OpenCV thread per worker (its pool has one per core by default: N workers would run N x cores
    # threads). Set in this process before forking: changing it in a forked child whose parent's OpenCV
    # pool was running can hang the child.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with ctx.Pool(processes=min(workers, len(tasks))) as pool:
            yield from pool.imap_unordered(fn, tasks, chunksize=1)
    finally:
        cv2.setNumThreads(threads)


def single_threaded_worker() -> None:
    """Keep this worker process (a Ray actor) to one core: OpenCV's own thread pool has one thread per
    core by default, so N workers on a node would run N x cores threads and slow each other down."""
    import cv2

    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)


def run_on_ray(
    rows: list[dict[str, Any]],
    worker_cls: type,
    constructor_args: tuple[Any, ...],
    workers: int,
    address: str | None = None,
    max_retries: int = 3,
) -> Iterator[dict[str, Any]]:
    """Run one Ray task per row (``worker_cls(*constructor_args)(row)`` in a worker process); yields the
    output rows as tasks finish.

    Plain Ray tasks, not Ray Data: a shard is a task of its own (one CPU), so a worker process or node
    that dies takes only the shards it was running with it, and Ray runs each of them again
    (``max_retries``: system failures only; a shard's own error is a result, never retried). Each worker
    process keeps one ``worker_cls`` instance per constructor arguments (built on its first task), so a
    log's sources are built once per process, not per shard. ``workers``: the tasks in flight are at most
    twice this (the rest wait in the driver); Ray runs as many at once as the cluster has CPUs for. Joins the cluster at ``address`` (or ``RAY_ADDRESS``), else starts
    a local one.

    Raises:
        ConfigError: Ray is not installed (``pip install 'priorkit[ray]'``).
    """
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray executor needs Ray: pip install 'priorkit[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    task = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(_ray_task)
    args_ref = ray.put((worker_cls, constructor_args))
    pending = list(rows)
    in_flight: list[Any] = []
    limit = 2 * max(1, workers)  # each worker has its next shard queued: no idle round trip to the driver
    while pending or in_flight:
        while pending and len(in_flight) < limit:
            in_flight.append(task.remote(args_ref, pending.pop(0)))
        done, in_flight = ray.wait(in_flight, num_returns=1)
        for ref in done:
            yield ray.get(ref)


_RAY_WORKERS: dict[int, Any] = {}


def _ray_task(args: tuple[type, tuple[Any, ...]], row: dict[str, Any]) -> dict[str, Any]:
    """One task on a Ray worker: the process's worker instance (built once) applied to one row."""
    worker_cls, constructor_args = args
    key = hash((worker_cls.__qualname__, repr(constructor_args)))
    worker = _RAY_WORKERS.get(key)
    if worker is None:
        _RAY_WORKERS.clear()  # one run at a time per process
        worker = _RAY_WORKERS[key] = worker_cls(*constructor_args)
    return worker(row)
