"""Cameras with lens distortion (cameras.json `distortion`): the schema accepts OpenCV's coefficients and refuses
values that cannot be a lens (typed 422 over HTTP, exit 2 on the command line); keypoints and NeRF frames are
undistorted to the pinhole camera of the same intrinsics."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient
from pydantic import ValidationError

from services.humans.inputs import pinhole_people
from services.nerf.data import load_dataset
from shared.config import Settings
from shared.contracts.boxes import Box
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.keypoints import NUM_JOINTS, PersonKeypoints
from shared.contracts.scene import SceneBox
from shared.geometry.distortion import undistort_image
from tests.conftest import REPO_ROOT, folder_roots, redis_db_url

API_REDIS = redis_db_url(13)
ACME = {"X-API-Key": "key-acme"}
K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])
DIST = [-0.25, 0.08, 0.001, -0.0015, -0.01]  # a wide lens' barrel distortion, OpenCV's order k1 k2 p1 p2 k3


def frame(distortion=None, **kw) -> CameraFrame:
    c2w = np.eye(4)
    return CameraFrame(image_name="a.png", width=640, height=480, intrinsics=K.tolist(), camtoworld=c2w.tolist(),
                       registered=True, distortion=distortion, **kw)


def test_distortion_is_typed_and_backward_compatible():
    f = frame(DIST)
    assert (f.distortion.k1, f.distortion.k2, f.distortion.p1, f.distortion.p2, f.distortion.k3) == tuple(DIST)
    assert frame({"k1": -0.25}).dist_coeffs().tolist() == [-0.25, 0, 0, 0, 0]
    assert frame([0.1, 0.0, 0.0, 0.0]).distortion.k3 == 0.0  # OpenCV's four-value form
    assert frame().dist_coeffs() is None and frame([0, 0, 0, 0, 0]).dist_coeffs() is None  # pinhole
    # A v1 file written before the field opens unchanged, and a written one reads back equal.
    old = json.loads(CamerasFile(frames=[frame()]).to_json())
    del old["frames"][0]["distortion"]
    assert CamerasFile.model_validate(old).frames[0].dist_coeffs() is None
    again = CamerasFile.model_validate_json(CamerasFile(frames=[f]).to_json())
    assert again.frames[0].distortion == f.distortion


@pytest.mark.parametrize("bad,words", [
    ([0.1, 0.2, 0.3], "got 3 values"),
    ([0.1, 0.0, 0.0, 0.0, 0.0, 0.0], "got 6 values"),
    ([float("nan"), 0, 0, 0], "finite"),
    ({"k1": float("inf")}, "finite"),
    ({"k1": 0.1, "k4": 0.2}, "k4"),  # a coefficient OpenCV's 5-term model has not
    ({"model": "fisheye", "k1": 0.1}, "model"),
    ([-3.0, 0.0, 0.0, 0.0], "folds the image over"),  # r(1 + k1 r^2) turns back inside the image
])
def test_bad_distortion_is_refused(bad, words):
    with pytest.raises(ValidationError, match=words):
        frame(bad)


def test_a_known_point_maps_to_its_pinhole_pixel():
    """A 3D point seen through the lens (cv2.projectPoints with the distortion) lands, once undistorted, where
    the pinhole camera of the same K puts it; the box follows."""
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([-1.2, -0.9], [1.2, 0.9], (NUM_JOINTS, 2)), np.full((NUM_JOINTS, 1), 1.5)], 1)
    distorted, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.array(DIST))
    distorted = distorted.reshape(-1, 2)
    pinhole = points[:, :2] / points[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    assert np.abs(distorted - pinhole).max() > 20  # the lens moves these points a lot
    conf = np.ones(NUM_JOINTS)
    conf[3] = 0.0  # an unseen joint stays as it is
    xy = np.where(conf[:, None] > 0, distorted, 0.0)
    person = PersonKeypoints(joints=xy.tolist(), confidence=conf.tolist(), score=1.0,
                             box=Box(x0=distorted[:, 0].min(), y0=distorted[:, 1].min(), x1=distorted[:, 0].max(),
                                     y1=distorted[:, 1].max()))
    (out,) = pinhole_people([person], frame(DIST))
    seen = conf > 0
    np.testing.assert_allclose(out.xy()[seen], pinhole[seen], atol=1e-3)
    assert out.xy()[3].tolist() == [0.0, 0.0]
    assert out.box.x0 <= pinhole[seen, 0].min() + 1e-3 and out.box.x1 >= pinhole[seen, 0].max() - 1e-3
    (same,) = pinhole_people([person], frame())
    assert same is person  # a pinhole camera leaves detections untouched


def test_nerf_frames_are_undistorted_and_unseen_pixels_dropped(tmp_path):
    """A bright dot where the lens puts a pinhole pixel comes back to that pixel; pixels the lens did not
    see are not training rays."""
    target = np.array([560.5, 420.5])  # a pixel centre near the corner, where the lens moves most
    ray = np.array([[(target[0] - K[0, 2]) / K[0, 0], (target[1] - K[1, 2]) / K[1, 1], 1.0]])
    seen_at, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), K, np.array(DIST))
    u, v = seen_at.reshape(2)
    img = np.zeros((480, 640, 3), np.uint8)
    cv2.circle(img, (int(round(u - 0.5)), int(round(v - 0.5))), 2, (255, 255, 255), -1)
    (tmp_path / "a.png").write_bytes(cv2.imencode(".png", img)[1].tobytes())
    cams = CamerasFile(frames=[frame(DIST)])
    box = SceneBox(aabb_min=[-1.0, -1.0, -1.0], aabb_max=[1.0, 1.0, 1.0])
    data = load_dataset(cams, tmp_path, box)
    got = data.image(0).numpy().sum(-1)
    yx = np.array(np.unravel_index(np.argmax(got), got.shape), float) + 0.5
    assert np.abs(yx[::-1] - target).max() <= 1.5, (yx[::-1], target, (u, v))
    assert data.valid_mask(0).numpy().all()  # a barrel lens saw all the pinhole view, and more
    pincushion = load_dataset(CamerasFile(frames=[frame([0.3, 0.0, 0.0, 0.0])]), tmp_path, box).valid_mask(0).numpy()
    assert pincushion[240, 320] and not pincushion[0, 0] and not pincushion.all()  # it never saw the pinhole corners
    plain = load_dataset(CamerasFile(frames=[frame()]), tmp_path, box)
    assert plain.valid_mask(0).numpy().all()
    assert np.array_equal(undistort_image(img, K, np.zeros(5)), img)


# ----------------------------------------------------------------------------- typed refusals at the boundaries
def bad_cameras_json(distortion) -> str:
    doc = json.loads(CamerasFile(frames=[frame()]).to_json())
    doc["frames"][0]["distortion"] = distortion
    return json.dumps(doc)


def test_cli_refuses_bad_distortion_with_exit_2(tmp_path, synthetic_episode):
    for bad in ("[0.1, 0.2]", '{"k1": NaN}'):
        cams = tmp_path / "cams.json"
        cams.write_text(bad_cameras_json(None).replace('"distortion": null', f'"distortion": {bad}'))
        r = subprocess.run([sys.executable, "-m", "services.cli.main", "run", str(synthetic_episode.root), "--out",
                            str(tmp_path / "out"), "--stages", "humans", "--cameras", str(cams), "--quiet"],
                           cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and "error [invalid_input]" in r.stderr and "distortion" in r.stderr, r.stderr


@pytest.fixture
def client(tmp_path):
    from services.api.main import create_app

    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes" / "ep").mkdir(parents=True)
    (tmp_path / "episodes" / "ep" / "a.png").write_bytes(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                        tenant_sources=folder_roots(tmp_path / "episodes"),
                        api_keys="key-acme:acme")
    with TestClient(create_app(settings)) as c:
        yield c, tmp_path / "episodes" / "ep"
    redis.Redis.from_url(API_REDIS).flushdb()


def test_api_refuses_bad_distortion_with_a_typed_422(client):
    c, folder = client
    source = {"kind": "folder", "path": str(folder)}
    for bad in ([0.1, 0.2], [-3.0, 0.0, 0.0, 0.0]):
        r = c.post("/v1/episodes", json={"source": source, "stages": ["sfm"], "cameras": json.loads(bad_cameras_json(bad))},
                   headers=ACME)
        assert r.status_code == 422, r.text
        assert r.json()["error"]["code"] == "invalid_input" and "distortion" in r.text
    ok = c.post("/v1/episodes", json={"source": source, "stages": ["sfm"], "cameras": json.loads(bad_cameras_json(DIST))},
                headers=ACME)
    assert ok.status_code == 202, ok.text
