"""The SfM stage's camera model option end to end: SIMPLE_RADIAL on the synthetic episode writes its k1 into
cameras.json, the COLMAP models and the nerfstudio / instant-ngp exports, consistently."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from services.pipeline.embedded import run_embedded
from services.sfm.config import SfmConfig
from services.sfm.export import instant_ngp_transforms, nerfstudio_transforms
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.geometry.camera_metrics import compare_camera_files

NERFSTUDIO_DISTORTION_KEYS = ("k1", "k2", "k3", "p1", "p2", "distortion_params")


def nerfstudio_distortion(meta: dict, frame: dict) -> list[float]:
    """nerfstudio 1.1.5, nerfstudio_dataparser.py: any distortion key at the top level fixes one distortion for
    every frame; otherwise each frame's k1..k3, p1, p2 (0 where absent)."""
    src = meta if any(k in meta for k in NERFSTUDIO_DISTORTION_KEYS) else frame
    return [float(src.get(k, 0.0)) for k in ("k1", "k2", "k3", "p1", "p2")]


def colmap_cameras(cameras_bin: Path) -> dict[int, tuple[int, list[float]]]:
    """COLMAP's cameras.bin (reconstruction_io.cc): id -> (model id, params); SIMPLE_RADIAL is model 2 (f, cx, cy, k)."""
    data = cameras_bin.read_bytes()
    n_params = {0: 3, 1: 4, 2: 4, 3: 5}
    out, pos = {}, 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        cam_id, model, _, _ = struct.unpack_from("<iiQQ", data, pos)
        params = list(struct.unpack_from(f"<{n_params[model]}d", data, pos + 24))
        out[cam_id] = (model, params)
        pos += 24 + 8 * n_params[model]
    return out


@pytest.fixture(scope="module")
def radial(synthetic_episode, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("radial")
    episode = root / "episode"
    shutil.copytree(synthetic_episode.root, episode, ignore=shutil.ignore_patterns("ground_truth"))
    out = root / "out"
    run_embedded(episode, out, ["sfm"], options={"preset": "quick", "sfm": {"camera_model": "SIMPLE_RADIAL"}},
                 progress=False)
    return out


def test_the_default_stays_simple_pinhole():
    assert SfmConfig().camera_model == "SIMPLE_PINHOLE"
    with pytest.raises(ValueError):
        SfmConfig(camera_model="OPENCV_FISHEYE")


def test_simple_radial_writes_k1_everywhere_consistently(radial, synthetic_episode):
    cams = CamerasFile.model_validate_json((radial / "cameras.json").read_text())
    reg = cams.registered()
    assert len(reg) >= 0.8 * len(cams.frames)
    errors, _ = compare_camera_files(cams, synthetic_episode.cameras)
    assert errors.median_focal_error_pct < 2.0 and errors.median_rotation_deg < 1.0
    for f in reg:  # the renderer is a pinhole: k1 is fitted, and near zero
        d = f.distortion
        assert d is not None and np.isfinite(d.k1) and abs(d.k1) < 0.05
        assert (d.k2, d.p1, d.p2, d.k3) == (0.0, 0.0, 0.0, 0.0)
    by_name = {f.image_name: f for f in reg}
    # COLMAP's own model: one SIMPLE_RADIAL camera per image, its k = cameras.json's k1.
    import cv2  # noqa: F401  (before pycolmap)
    import pycolmap

    rec = pycolmap.Reconstruction(str(radial / "sfm" / "model" / "binary"))
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model.name == "SIMPLE_RADIAL"
        assert float(cam.params[3]) == pytest.approx(by_name[im.name].distortion.k1)
    # The release layout's COLMAP model keeps the model and its parameters.
    release = colmap_cameras(radial / "exports" / "sitcoms3d" / "colmap" / "cameras.bin")
    assert len(release) == len(reg) and {m for m, _ in release.values()} == {2}
    assert sorted(p[3] for _, p in release.values()) == pytest.approx(sorted(f.distortion.k1 for f in reg))
    # nerfstudio reads each frame's k1 (no top-level coefficient hides them); instant-ngp gets a top-level one.
    ns = json.loads((radial / "exports" / "nerfstudio" / "transforms.json").read_text())
    assert len(ns["frames"]) == len(reg)
    for fr in ns["frames"]:
        name = fr["file_path"].removeprefix("../../frames/")
        assert nerfstudio_distortion(ns, fr) == pytest.approx([by_name[name].distortion.k1, 0, 0, 0, 0])
    ngp = json.loads((radial / "exports" / "instant_ngp" / "transforms.json").read_text())
    assert all(k in ngp for k in ("k1", "k2", "p1", "p2")) and all("k1" in fr for fr in ngp["frames"])
    release_cams = json.loads((radial / "exports" / "sitcoms3d" / "cameras.json").read_text())
    assert all(len(fr["distortion"]) == 5 for fr in release_cams["frames"])


def test_one_shared_distortion_goes_to_the_top_level():
    """Every frame the same lens (or all pinhole): nerfstudio's top-level coefficients carry it."""
    K = [[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]
    frames = [CameraFrame(image_name=f"{i}.png", width=320, height=240, intrinsics=K, camtoworld=np.eye(4).tolist(),
                          registered=True, distortion=[0.05, -0.01, 0.0, 0.0]) for i in range(3)]
    ns = nerfstudio_transforms(CamerasFile(frames=frames), with_masks=False, with_points=False)
    assert ns["k1"] == 0.05 and ns["k2"] == -0.01
    assert all(nerfstudio_distortion(ns, fr) == [0.05, -0.01, 0.0, 0.0, 0.0] for fr in ns["frames"])
    frames[1] = frames[1].model_copy(update={"distortion": None})
    ns = nerfstudio_transforms(CamerasFile(frames=frames), with_masks=False, with_points=False)
    assert "k1" not in ns and [nerfstudio_distortion(ns, fr)[0] for fr in ns["frames"]] == [0.05, 0.0, 0.05]
    assert instant_ngp_transforms(CamerasFile(frames=frames))["k1"] in (0.05, 0.0)
