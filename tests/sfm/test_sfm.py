"""The SfM stage on the synthetic episode (ground truth known), in the embedded runner."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.pipeline.embedded import run_embedded
from services.sfm.export import NERFSTUDIO_APPLIED_TRANSFORM
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import EpisodeManifest, FrameIndex, FrameRole
from shared.geometry.camera_metrics import compare_camera_files
from shared.geometry.conventions import opengl_to_opencv_c2w

QUICK = {"preset": "quick"}


def copy_episode(src: Path, dest: Path) -> Path:
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("ground_truth"))
    return dest


@pytest.fixture(scope="module")
def reconstructed(synthetic_episode, tmp_path_factory):
    """The synthetic episode plus one frame of pure noise that cannot register, run through the stage."""
    root = tmp_path_factory.mktemp("sfm")
    episode = copy_episode(synthetic_episode.root, root / "episode")
    manifest = EpisodeManifest.model_validate_json((episode / "episode.json").read_text())
    noise = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    cv2.imwrite(str(episode / "images" / "zz_noise.png"), noise)
    last = manifest.frames[-1]
    manifest.frames.append(last.model_copy(update={"image": "images/zz_noise.png", "shot": "noise",
                                                   "time_s": (last.time_s or 0) + 1, "mask": None}))
    (episode / "episode.json").write_text(manifest.model_dump_json())
    out = root / "out"
    written = run_embedded(episode, out, ["sfm"], options=QUICK, progress=False)
    return out, written


def test_cameras_match_ground_truth(reconstructed, synthetic_episode):
    out, _ = reconstructed
    cams = CamerasFile.model_validate_json((out / "cameras.json").read_text())
    errors, _ = compare_camera_files(cams, synthetic_episode.cameras)
    assert errors.matched == len(synthetic_episode.cameras.frames)
    assert errors.median_rotation_deg < 0.5
    assert errors.median_center_error_pct_of_spread < 1.0
    assert errors.median_focal_error_pct < 2.0
    # every frame keeps its shot and time; per-frame focal lengths differ between shots (zoom)
    gt = synthetic_episode.cameras.by_name()
    for f in cams.registered():
        assert f.shot == gt[f.image_name].shot and f.time_s == pytest.approx(gt[f.image_name].time_s)
    assert len({round(f.K()[0, 0]) for f in cams.registered()}) > 3


def test_unregistrable_frame_is_marked_not_dropped(reconstructed):
    out, _ = reconstructed
    cams = CamerasFile.model_validate_json((out / "cameras.json").read_text()).by_name()
    noise = cams["images/zz_noise.png"]
    assert noise.registered is False and noise.camtoworld is None
    report = (out / "sfm" / "report.json").read_text()
    assert "images/zz_noise.png" in report


def test_artifacts_written(reconstructed):
    out, written = reconstructed
    index = FrameIndex.model_validate_json((out / "frames.json").read_text())
    assert {f.role for f in index.frames} == {FrameRole.KEYFRAME, FrameRole.SAMPLE}
    for rec in index.frames:
        assert (out / "frames" / rec.image_name).is_file()
        if rec.mask_name:
            mask = cv2.imread(str(out / "masks" / rec.mask_name), cv2.IMREAD_GRAYSCALE)
            assert mask.shape == (rec.height, rec.width)
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (out / "sfm" / "model" / "binary" / name).is_file()
    assert (out / "sfm" / "model" / "text" / "images.txt").is_file()
    assert (out / "sfm" / "points3d.ply").stat().st_size > 1000
    assert "cameras.json" in written["sfm"] and "frames.json" in written["ingest"]  # sfm required ingest


def to_colmap_world(transform_matrix: list) -> np.ndarray:
    applied = np.eye(4)
    applied[:3] = NERFSTUDIO_APPLIED_TRANSFORM
    return np.linalg.inv(applied) @ np.asarray(transform_matrix)


def test_exports_agree_with_cameras(reconstructed):
    out, _ = reconstructed
    import json

    cams = CamerasFile.model_validate_json((out / "cameras.json").read_text())
    ns = json.loads((out / "exports" / "nerfstudio" / "transforms.json").read_text())
    release = json.loads((out / "exports" / "sitcoms3d" / "cameras.json").read_text())
    by_name = cams.by_name()
    for fr in ns["frames"]:
        name = fr["file_path"].removeprefix("../../frames/")
        np.testing.assert_allclose(opengl_to_opencv_c2w(to_colmap_world(fr["transform_matrix"])), by_name[name].c2w(),
                                   atol=1e-9)
        assert fr["fl_x"] == pytest.approx(by_name[name].K()[0, 0])
    pct, scale = np.array(release["point_cloud_transform"]), release["scale_factor"]
    for fr in release["frames"]:
        c2w = np.array(fr["camtoworld"])
        c2w[:3, 3] *= scale
        back = np.linalg.inv(pct) @ c2w
        np.testing.assert_allclose(opengl_to_opencv_c2w(back), by_name["images/" + fr["image_name"]].c2w(), atol=1e-4)
    box = np.array(release["bbox"])
    assert np.linalg.norm(box[1] - box[0]) == pytest.approx(5.0)


def test_known_cameras_skip_reconstruction(synthetic_episode, tmp_path):
    episode = copy_episode(synthetic_episode.root, tmp_path / "episode")
    gt_path = tmp_path / "gt.json"
    gt_path.write_text(synthetic_episode.cameras.to_json())
    out = tmp_path / "out"
    stale = [out / k for k in ("sfm/model/text/images.txt", "sfm/model/binary/points3D.bin", "sfm/points3d.ply",
                               "exports/sitcoms3d/colmap/sparse/0/images.txt", "exports/nerfstudio/sparse_pc.ply")]
    for path in stale:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("not of these cameras")
    written = run_embedded(episode, out, ["sfm"], cameras=gt_path, progress=False)
    assert not any(p.exists() for p in stale)  # its world is not the known cameras': nothing may read it as theirs
    cams = CamerasFile.model_validate_json((out / "cameras.json").read_text())
    assert len(cams.registered()) == len(synthetic_episode.cameras.frames)
    for f in cams.registered():
        np.testing.assert_allclose(f.c2w(), synthetic_episode.cameras.by_name()[f.image_name].c2w())
    assert not any(k.startswith("sfm/model") for k in written["sfm"])


def test_retrieval_matching_on_a_larger_budget(synthetic_episode, tmp_path):
    """The scalable strategy (VLAD retrieval + sequential neighbours) registers the episode too."""
    episode = copy_episode(synthetic_episode.root, tmp_path / "episode")
    options = {"preset": "quick", "sfm": {"matching": {"strategy": "retrieval", "retrieval_neighbours": 5}}}
    out = tmp_path / "out"
    run_embedded(episode, out, ["sfm"], options=options, progress=False)
    cams = CamerasFile.model_validate_json((out / "cameras.json").read_text())
    assert (out / "sfm" / "report.json").read_text().count('"retrieval"') == 1
    errors, _ = compare_camera_files(cams, synthetic_episode.cameras)
    assert len(cams.registered()) >= len(cams.frames) - 1
    assert errors.median_rotation_deg < 1.0
