"""Synthetic cameras and people for the human-fitting tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.humans.cameras import Camera
from services.humans.keypoints_io import Box, PersonKeypoints

POSE2SIM = Path("/work/shared/data/pose2sim_lab/Pose2Sim/S00_Demo_Session")
POSE2SIM_TRIAL = POSE2SIM / "S00_P00_SingleParticipant" / "S00_P00_T01_BalancingTrial"


def look_at(eye, target, focal: float = 1200.0, size: tuple[int, int] = (1280, 960)) -> Camera:
    """A camera at `eye` looking at `target`, world Z up, OpenCV axes."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w, h = size
    K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    return Camera(K, R, -R @ eye, w, h)


def person_from_joints(camera: Camera, joints_world: np.ndarray, conf: np.ndarray | None = None) -> PersonKeypoints:
    xy = camera.project(joints_world)
    c = np.ones(len(xy)) if conf is None else conf
    seen = xy[c > 0]
    lo, hi = seen.min(0), seen.max(0)
    return PersonKeypoints(
        joints=np.where(c[:, None] > 0, xy, 0.0).tolist(), confidence=c.tolist(),
        box=Box(x0=lo[0], y0=lo[1], x1=hi[0], y1=hi[1]), score=1.0,
    )


def random_bodies(body, n: int, seed: int, spread: float = 0.9):
    """n plausible bodies side by side: moderate random pose, hinges bent the right way, adult shapes."""
    g = torch.Generator().manual_seed(seed)
    p = body.zero_params(n)
    p.pose = 0.2 * torch.randn(n, body.num_pose, 3, generator=g)
    for h in body.hinges:
        p.pose[:, h.pose_index] = torch.tensor(h.axis) * (0.2 + 0.8 * torch.rand(n, 1, generator=g))
    p.shape = 0.35 + 0.3 * torch.rand(n, body.num_shape, generator=g)
    p.orient = torch.zeros(n, 3)
    p.orient[:, 2] = 2 * np.pi * torch.rand(n, generator=g) - np.pi
    xs = torch.linspace(-spread, spread, n) if n > 1 else torch.zeros(1)
    p.transl = torch.stack([xs, 0.3 * torch.rand(n, generator=g), torch.full((n,), 0.95)], 1)
    return p
