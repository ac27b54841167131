"""One anny body model per session (tests/humans' fixture) and a cast posed on it."""

from __future__ import annotations

import numpy as np
import pytest

from tests.humans.conftest import _one_thread, body  # noqa: F401  (fixtures)


@pytest.fixture(scope="session")
def cast(body):  # noqa: F811
    from shared.synthetic.sitcom.cast import Cast

    return Cast(body)


@pytest.fixture(scope="session")
def actors(cast):
    return cast.cast(3, (1.6, 1.85), np.random.default_rng(3))
