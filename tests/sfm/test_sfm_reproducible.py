"""The same real frames and options through the sfm stage twice give the same cameras (issue: the same 66 film
frames registered 13 and then 9). Matching and mapping run ordered (`SfmConfig.deterministic`, the default)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from services.pipeline.embedded import run_embedded
from shared.contracts.cameras import CamerasFile
from tests.conftest import shared_data


@pytest.fixture(scope="module")
def fox_frames(tmp_path_factory) -> Path:
    """The first 14 real phone photos of the fox, 270x480."""
    fox = shared_data("fox", "data", "nerf", "fox", "images")
    folder = tmp_path_factory.mktemp("fox") / "episode"
    (folder / "images").mkdir(parents=True)
    for src in sorted(fox.glob("*.jpg"))[:14]:
        img = cv2.resize(cv2.imread(str(src)), (270, 480), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(folder / "images" / src.name), img)
    return folder


def cameras_of(episode: Path, out: Path) -> CamerasFile:
    run_embedded(episode, out, ["sfm"], options={"preset": "quick", "ingest": {"masker": "none"}}, progress=False)
    return CamerasFile.model_validate_json((out / "cameras.json").read_text())


def test_the_same_frames_twice_give_the_same_cameras(fox_frames: Path, tmp_path: Path):
    first, second = cameras_of(fox_frames, tmp_path / "a"), cameras_of(fox_frames, tmp_path / "b")
    registered = [f.image_name for f in first.registered()]
    assert len(registered) >= 12
    assert registered == [f.image_name for f in second.registered()]
    again = second.by_name()
    for f in first.registered():
        g = again[f.image_name]
        np.testing.assert_allclose(f.K(), g.K(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f.c2w(), g.c2w(), rtol=1e-9, atol=1e-9)
