"""Known bodies seen by known cameras: the ground truth that tests and the speed benchmark fit against."""

from __future__ import annotations

import numpy as np
import torch

from services.humans.body.interface import BodyModel, BodyParams
from services.humans.cameras import Camera
from shared.contracts.keypoints import PersonKeypoints
from shared.contracts.boxes import Box
from shared.geometry.conventions import look_at


def look_at_camera(eye, target, focal: float = 1200.0, size: tuple[int, int] = (1280, 960)) -> Camera:
    """A pinhole camera at `eye` looking at `target` in a z-up world, principal point at the centre."""
    c2w = look_at(np.asarray(eye, float), np.asarray(target, float))
    R = c2w[:3, :3].T
    w, h = size
    K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    return Camera(K, R, -R @ c2w[:3, 3], w, h)


def person_from_joints(camera: Camera, joints_world: np.ndarray, conf: np.ndarray | None = None,
                       noise_px: float = 0.0, rng: np.random.Generator | None = None, score: float = 1.0
                       ) -> PersonKeypoints:
    """The 2D detection a perfect (or `noise_px`-noisy) detector would give; joints with conf 0 are unseen."""
    xy = camera.project(joints_world)
    if noise_px > 0:
        xy = xy + (rng or np.random.default_rng()).normal(0, noise_px, xy.shape)
    c = np.ones(len(xy)) if conf is None else np.asarray(conf, float)
    seen = xy[c > 0]
    lo, hi = seen.min(0), seen.max(0)
    return PersonKeypoints(
        joints=np.where(c[:, None] > 0, xy, 0.0).tolist(), confidence=c.tolist(),
        box=Box(x0=lo[0], y0=lo[1], x1=hi[0], y1=hi[1]), score=score,
    )


def random_bodies(body: BodyModel, n: int, seed: int, spread: float = 0.9, depth_jitter: float = 0.3) -> BodyParams:
    """n plausible bodies side by side along x: moderate random pose, hinges bent the right way, adult shapes."""
    g = torch.Generator().manual_seed(seed)
    p = body.zero_params(n)
    p.pose = 0.2 * torch.randn(n, body.num_pose, 3, generator=g)
    for h in body.hinges:
        p.pose[:, h.pose_index] = torch.tensor(h.axis) * (0.2 + 0.8 * torch.rand(n, 1, generator=g))
    p.shape = 0.35 + 0.3 * torch.rand(n, body.num_shape, generator=g)
    p.orient = torch.zeros(n, 3)
    p.orient[:, 2] = 2 * np.pi * torch.rand(n, generator=g) - np.pi
    xs = torch.linspace(-spread, spread, n) if n > 1 else torch.zeros(1)
    p.transl = torch.stack([xs, depth_jitter * torch.rand(n, generator=g), torch.full((n,), 0.95)], 1)
    return p
