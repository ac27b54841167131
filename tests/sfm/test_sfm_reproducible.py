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
    """SIFT on 4 keyframes, exhaustive matching among them, then SIFT on 4 samples into that database, as the stage
    does, on `threads` (runs of 2 images, so both extractions are split): every row of the database's tables."""
    import sqlite3

    from services.sfm.colmap import ColmapJob, _extract, _match_keyframes, _pycolmap
    from services.sfm.config import SfmConfig

    pycolmap = _pycolmap()
    names = sorted(p.relative_to(frames).as_posix() for p in frames.glob("images/*.jpg"))[:8]
    job = ColmapJob(image_dir=frames, keyframes=names[:4], work_dir=work,
                    config=SfmConfig(max_image_size=480, max_num_features=1024, num_threads=threads))
    work.mkdir(parents=True)
    db = work / "database.db"
    _extract(pycolmap, db, job, names[:4])
    _match_keyframes(pycolmap, db, job, "exhaustive")
    _extract(pycolmap, db, job, names[4:])  # merged into a database holding matches and two-view geometries
    assert sorted(p.name for p in work.iterdir()) == ["database.db"]  # the runs' databases merged and removed
    with sqlite3.connect(db) as con:
        return [(table, *row) for table in ("cameras", "rigs", "frames", "images", "keypoints", "descriptors", "matches",
                                            "two_view_geometries")
                for row in con.execute(f"SELECT * FROM {table} ORDER BY 1")]


def test_two_threads_give_the_one_thread_database(fox_frames: Path, tmp_path: Path, monkeypatch):
    from services.sfm import colmap

    monkeypatch.setattr(colmap, "_MIN_RUN_IMAGES", 2)
    one = _database_tables(fox_frames, tmp_path / "one", 1)
    assert sum(row[0] == "images" for row in one) == 8
    assert sum(row[0] == "matches" and row[2] > 0 for row in one) > 0  # 6 keyframe pairs, some of them matched
    assert sum(row[0] == "two_view_geometries" and row[2] > 0 for row in one) > 0
    assert _database_tables(fox_frames, tmp_path / "two", 2) == one


def test_a_failed_split_extraction_leaves_no_run_database(tmp_path: Path, monkeypatch):
    from services.sfm import colmap
    from services.sfm.config import SfmConfig

    def extract_into(pycolmap, db_path: Path, job, names: list[str], threads: int) -> None:
        db_path.write_bytes(b"")  # the run's database exists when its extraction fails
        if "f9.jpg" in names:
            raise RuntimeError("extraction failed")

    monkeypatch.setattr(colmap, "_extract_into", extract_into)
    names = [f"f{k}.jpg" for k in range(16)]
    job = colmap.ColmapJob(image_dir=tmp_path, keyframes=names, work_dir=tmp_path, config=SfmConfig(num_threads=2))
    with pytest.raises(RuntimeError, match="extraction failed"):
        colmap._extract(None, tmp_path / "database.db", job, names)
    assert list(tmp_path.iterdir()) == []
