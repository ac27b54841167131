"""Head rotation from the face keypoints alone: PnP of the detected nose, eyes and ears against the same points of
the person's own canonical (rest-pose) anny face, started from the fitted head. Where the face is seen it measures
the head's turn without the fit's pose prior pulling the head towards the body."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.anny import AnnyBody
from services.humans.cameras import Camera
from shared.contracts.humans import PersonFit

FACE = list(skeleton.FACE)


def canonical_faces(body: AnnyBody, fits: Sequence[PersonFit]) -> np.ndarray:
    """[N,5,3] the fits' face joints at the rest pose (head frame = world-aligned canonical frame), metres."""
    if not fits:
        return np.zeros((0, len(FACE), 3))
    shapes = np.array([f.params.shape for f in fits], dtype=float)
    unique, inverse = np.unique(shapes, axis=0, return_inverse=True)
    with torch.no_grad():
        joints = body.canonical_joints(torch.as_tensor(unique, dtype=body.dtype)).double().numpy()
    return joints[inverse.reshape(-1)][:, FACE]


def face_head_rotation(face_rest: np.ndarray, fit: PersonFit, camera: Camera, start: np.ndarray,
                       min_confidence: float, max_error_px: float) -> np.ndarray | None:
    """World rotation of the head from the face keypoints seen with at least `min_confidence` (four or more), or
    None when too few are seen or the PnP reprojects them worse than `max_error_px` (median)."""
    kp = np.asarray(fit.keypoints)[FACE]
    seen = kp[:, 2] >= min_confidence
    if seen.sum() < 4:
        return None
    obj = face_rest[seen] - face_rest[seen].mean(0)
    img = kp[seen, :2]
    rvec0, _ = cv2.Rodrigues(camera.R @ start)  # head -> camera
    # the face's depth from its size (metres, whatever the world's unit), along the ray through its centre
    size_m = np.linalg.norm(obj, axis=1).mean()
    size_px = np.linalg.norm(img - img.mean(0), axis=1).mean()
    ray = np.linalg.solve(camera.K, np.r_[img.mean(0), 1.0])
    t0 = ray * camera.K[0, 0] * size_m / max(size_px, 1e-6)
    ok, rvec, tvec = cv2.solvePnP(obj, img.astype(np.float64), camera.K, None, rvec0, t0.reshape(3, 1),
                                  useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok or tvec[2, 0] <= 0:
        return None
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, None)
    if np.median(np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)) > max_error_px:
        return None
    return camera.R.T @ cv2.Rodrigues(rvec)[0]
