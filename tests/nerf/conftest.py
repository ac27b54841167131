from __future__ import annotations

import pytest
import torch

from services.nerf.scene_box import SceneBox, SceneBoxConfig
from tests.nerf.nerf_testkit import SyntheticScene, make_scene


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def scene() -> SyntheticScene:
    return make_scene(num_train=8, size=40)


@pytest.fixture(scope="session")
def scene_box(scene: SyntheticScene) -> SceneBox:
    return SceneBox.from_points(scene.points, config=SceneBoxConfig(margin=0.05))
