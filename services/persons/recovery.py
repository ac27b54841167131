"""Third-party models (MediaPipe's graphs, the person detector) that can fail on one input without the stage
failing: a failing call is tried once more on a fresh instance of the model, and a second failure becomes the
caller's per-frame warning instead of taking the stage down."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Generic, TypeVar

import numpy as np

from shared.errors import InputError

M = TypeVar("M")
R = TypeVar("R")


def flushing_denormals() -> bool:
    """Whether this thread's CPU treats denormal floats as zero (x86 DAZ, set with flush-to-zero by
    torch.set_flush_denormal(True)): a denormal times one is then zero."""
    tiny = np.array([1e-40], np.float32)
    return bool((tiny * np.float32(1.0))[0] == 0.0)


@contextmanager
def denormals_kept() -> Iterator[None]:
    """Build a MediaPipe graph with denormals kept. A graph built while this thread flushes them (torch's flag, left
    on by code that trains with it) fails for good: its threads inherit the builder's float mode, and in them
    XNNPack's setup fails ("XNNPack delegate failed to reshape runtime", the node "failed to prepare"); a graph
    built with them kept runs whatever the mode later. Only torch's flag can be undone here, and it is restored."""
    torch = sys.modules.get("torch")  # nothing else sets it in this product; never imported for this
    if torch is None or not flushing_denormals():
        yield
        return
    torch.set_flush_denormal(False)
    try:
        yield
    finally:
        torch.set_flush_denormal(True)


class ModelFailure(RuntimeError):
    """The model failed on this input twice: once on the instance in use, once on a fresh one."""


def _close(model: object) -> None:
    close = getattr(model, "close", None)
    if callable(close):
        try:
            close()
        except Exception:  # a broken graph may fail to close too; it is dropped either way
            pass


class FreshOnFailure(Generic[M]):
    """Holds one model built by `build`. `call(fn)` runs `fn(model)`; when it raises (anything but an InputError,
    which is the input's fault), the model is closed, rebuilt and `fn` run again. `retries` counts the rebuilds."""

    def __init__(self, build: Callable[[], M]) -> None:
        self._build = build
        self._model: M | None = None
        self.retries = 0

    @property
    def model(self) -> M:
        if self._model is None:
            self._model = self._build()
        return self._model

    def call(self, fn: Callable[[M], R], on_retry: Callable[[str], None] | None = None) -> R:
        try:
            return fn(self.model)
        except InputError:
            raise
        except Exception as first:
            reason = f"{type(first).__name__}: {first}"
            self.close()
            self.retries += 1
            if on_retry is not None:
                on_retry(reason)
            try:
                return fn(self.model)
            except InputError:
                raise
            except Exception as second:
                self.close()  # the next input starts on a fresh instance as well
                raise ModelFailure(f"{reason}; again on a fresh instance: {type(second).__name__}: {second}") from second

    def close(self) -> None:
        if self._model is not None:
            _close(self._model)
            self._model = None
