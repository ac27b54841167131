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



def _database_tables(frames: Path, work: Path, threads: int) -> list[tuple]:
    """SIFT on 6 frames (two calls: 4 frames, then 2 more, as the stage extracts keyframes then samples) and
    exhaustive matching, on `threads`: every row of the database's tables."""
    import sqlite3

    from services.sfm.colmap import ColmapJob, _extract, _match_keyframes, _pycolmap
    from services.sfm.config import SfmConfig

    pycolmap = _pycolmap()
    names = sorted(p.relative_to(frames).as_posix() for p in frames.glob("images/*.jpg"))[:6]
    job = ColmapJob(image_dir=frames, keyframes=names, work_dir=work,
                    config=SfmConfig(max_image_size=480, max_num_features=1024, num_threads=threads))
    work.mkdir(parents=True)
    db = work / "database.db"
    _extract(pycolmap, db, job, names[:4])
    _extract(pycolmap, db, job, names[4:])
    _match_keyframes(pycolmap, db, job, "exhaustive")
    assert sorted(p.name for p in work.iterdir()) == ["database.db"]  # the runs' databases merged and removed
    with sqlite3.connect(db) as con:
        return [(table, *row) for table in ("cameras", "rigs", "frames", "images", "keypoints", "descriptors", "matches",
                                            "two_view_geometries")
                for row in con.execute(f"SELECT * FROM {table} ORDER BY 1")]


def test_two_threads_give_the_one_thread_database(fox_frames: Path, tmp_path: Path):
    one = _database_tables(fox_frames, tmp_path / "one", 1)
    assert sum(row[0] == "images" for row in one) == 6
    assert sum(row[0] == "matches" and row[2] > 0 for row in one) > 0  # 15 pairs, some of them matched
    assert _database_tables(fox_frames, tmp_path / "two", 2) == one
