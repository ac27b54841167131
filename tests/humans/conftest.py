"""Shared fixtures: one anny body model per session, synthetic cameras and people.

The anny model is built once into the user cache (`$SITCOMS3D_ANNY_CACHE_DIR`, else
~/.cache/sitcoms3d/anny): about a minute and ~790 MB the very first time on a clean machine,
~0.4 s afterwards. Set SITCOMS3D_ANNY_CACHE_DIR to a scratch folder to keep it elsewhere.
"""

from __future__ import annotations

import pytest
import torch

@pytest.fixture(scope="session", autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def body():
    pytest.importorskip("anny")
    pytest.importorskip("roma")
    from services.humans.body.anny import AnnyBody

    return AnnyBody()
