"""Where shard tasks run: in this process, or in a pool of forked worker processes.

Workers are forked after the per-log sources are built, so each inherits the parsed, projected and
indexed map (copy-on-write) instead of parsing it again. Results come back as they finish; which shard a
frame lands in never depends on the number of workers.
"""

from __future__ import annotations

import multiprocessing
import os
from typing import Callable, Iterator, Sequence, TypeVar

__all__ = ["run_tasks", "default_workers"]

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
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(processes=min(workers, len(tasks))) as pool:
        yield from pool.imap_unordered(fn, tasks, chunksize=1)
