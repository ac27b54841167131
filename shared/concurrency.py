"""Cores this process may use, and an ordered map over a few worker threads."""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")


def usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def in_order(fn: Callable[[T], R], items: Iterable[T], workers: int, ahead: int = 2) -> Iterator[R]:
    """`map(fn, items)` on `workers` threads, results in the items' order. Items are taken from `items` only as
    results are consumed (at most `ahead` x `workers` at once), so a check in the iterator (cancellation, progress)
    runs as the work goes on. An exception of `fn` is raised where its result is due; work not yet started is
    dropped when the consumer stops. With one worker: in this thread, one item at a time. Worth it where `fn`
    spends its time in native code that releases the GIL (OpenCV, MediaPipe)."""
    if workers <= 1:
        yield from map(fn, items)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="in-order")
    pending: deque[Future[R]] = deque()
    try:
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= ahead * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
