"""Cores this process may use, an ordered map over a few worker threads, and a pool of models for them."""

from __future__ import annotations

import contextlib
import os
import queue
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, Protocol, TypeVar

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


class Closable(Protocol):
    def close(self) -> None: ...


M = TypeVar("M", bound=Closable)


class ModelPool(Generic[M]):
    """`workers` models for as many threads, each model used by one thread at a time (`free`), and `ordered_map`
    over them. Leaving the pool closes the models: leave `ordered_map` first, so its threads stop before the models
    they may be using are closed."""

    def __init__(self, build: Callable[[int], M], workers: int, models: int | None = None) -> None:
        """`models`: how many to build (default `workers`; 0 where the work needs none)."""
        self.workers = workers
        self.models = [build(k) for k in range(workers if models is None else models)]
        self._idle: queue.SimpleQueue[M] = queue.SimpleQueue()
        for model in self.models:
            self._idle.put(model)

    @contextlib.contextmanager
    def free(self) -> Iterator[M]:
        model = self._idle.get()  # as many models as threads: one is always free
        try:
            yield model
        finally:
            self._idle.put(model)

    def ordered_map(self, fn: Callable[[int], R], count: int, check: Callable[[], None]
                    ) -> contextlib.closing[Iterator[R]]:
        """`fn(0) .. fn(count - 1)` on the pool's threads (`in_order`), `check()` (cancellation) before each item is
        handed out; to be used in a `with`, which stops the threads."""
        def submitted() -> Iterator[int]:
            for k in range(count):
                check()  # told as the results are consumed: the workers run ahead
                yield k

        return contextlib.closing(in_order(fn, submitted(), self.workers))

    def close(self) -> None:
        for model in self.models:
            model.close()

    def __enter__(self) -> ModelPool[M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
