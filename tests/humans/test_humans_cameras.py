"""Camera helpers against the shared cameras contract, DLT triangulation, and the Adam fallback solver."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.humans.synthetic import look_at_camera as look_at, person_from_joints, random_bodies
from evaluation.humans import metrics
from services.humans.fit.config import FitConfig, FitStage, MonocularConfig
from services.humans.cameras import Camera, heuristic_K, relative_pose, triangulate_dlt
from services.humans.fit.monocular import fit_monocular
from shared.contracts.cameras import CameraFrame
from shared.errors import InputError


def test_from_frame_and_projection():
    cam = look_at([1.0, -3.0, 1.5], [0.0, 0.0, 1.0])
    c2w = np.eye(4)
    c2w[:3, :3] = cam.R.T
    c2w[:3, 3] = cam.center
    frame = CameraFrame(image_name="f.png", width=1280, height=960, intrinsics=cam.K.tolist(), camtoworld=c2w.tolist(), registered=True)
    back = Camera.from_frame(frame)
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 0.3 + [0, 0, 1]
    assert np.allclose(back.project(pts), cam.project(pts))
    assert np.allclose(back.to_world(back.to_camera(pts)), pts)
    with pytest.raises(InputError):
        Camera.from_frame(CameraFrame(image_name="g.png", width=10, height=10))
    R, t = relative_pose(cam, back)
    assert np.allclose(R, np.eye(3)) and np.allclose(t, 0)
    assert heuristic_K(1920, 1080)[0, 0] == 1920


def test_triangulate_dlt():
    cams = [look_at([0, -4, 1.2], [0, 0, 1]), look_at([3, -3, 1.5], [0, 0, 1]), look_at([-3, -3, 2.0], [0, 0, 1])]
    X = np.array([[0.1, 0.2, 1.1], [-0.3, 0.0, 0.5]])
    P = np.stack([c.P for c in cams])
    x = np.stack([c.project(X) for c in cams], 1)  # [2,V,2]
    out = triangulate_dlt(np.broadcast_to(P, (2, 3, 3, 4)), x, np.ones((2, 3)))
    assert np.allclose(out, X, atol=1e-6)
    # With noise the row scaling matters: unscaled rows are the textbook system (x P3 - P1, y P3 - P2).
    noisy = x + np.random.default_rng(0).normal(0, 3.0, x.shape)
    w = np.array([[1.0, 0.5, 0.8], [0.3, 1.0, 1.0]])
    unscaled = triangulate_dlt(np.broadcast_to(P, (2, 3, 3, 4)), noisy, w, normalise_rows=False)
    for j in range(2):
        A = np.concatenate([wv * np.stack([u * Pv[2] - Pv[0], v * Pv[2] - Pv[1]]) for Pv, (u, v), wv in zip(P, noisy[j], w[j])])
        h = np.linalg.svd(A)[2][-1]
        assert np.allclose(unscaled[j], h[:3] / h[3], atol=1e-9)
    scaled = triangulate_dlt(np.broadcast_to(P, (2, 3, 3, 4)), noisy, w)
    assert not np.allclose(scaled, unscaled, atol=1e-9)
    one_view = triangulate_dlt(np.broadcast_to(P, (2, 3, 3, 4)), x, np.array([[1, 0, 0], [1, 1, 0]]))
    assert np.isnan(one_view[0]).all() and np.allclose(one_view[1], X[1], atol=1e-6)


def test_adam_solver_runs(body):
    """Smoke test of the fallback for body models without analytic Jacobians (slower to converge than LM)."""
    truth = random_bodies(body, 1, seed=9)
    joints = body(truth).joints.double().numpy()
    cam = look_at([0.0, -4.0, 1.3], [0.0, 0.0, 0.9])
    stages = (FitStage(iters=20, free=("root",), lr=0.05), FitStage(iters=40, lr=0.02))
    cfg = MonocularConfig(fit=FitConfig(solver="adam", stages=stages))
    fit = fit_monocular(body, [cam], [person_from_joints(cam, joints[0])], truth.shape, cfg)
    assert np.isfinite(fit.joints).all()
    assert fit.reproj_px[0] < 20.0 and metrics.pa_mpjpe(fit.joints[0], joints[0]) < 0.25
