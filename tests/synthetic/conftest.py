"""A tiny generated sitcom episode, made once per test session (anny and embreex needed)."""

from __future__ import annotations

import pytest

from shared.synthetic.sitcom import SitcomEpisode, generate_sitcom_episode, sitcom_config

TINY = {"seed": 4, "n_actors": 2, "n_cameras": 2, "n_shots": 3, "shot_seconds": (1.0, 1.5), "fps": 2.0,
        "width": 256, "height": 144, "texels_per_m": 100.0}


@pytest.fixture(scope="session")
def episode(tmp_path_factory: pytest.TempPathFactory) -> SitcomEpisode:
    pytest.importorskip("anny")
    pytest.importorskip("embreex")
    return generate_sitcom_episode(tmp_path_factory.mktemp("sitcom"), sitcom_config(TINY))
