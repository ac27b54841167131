"""The gaze ray of a fitted person: from the midpoint of the eyes along the head bone's forward axis.

The canonical anny body faces -Y (services/humans/body/interface.py), so the head's forward is the head bone's
posed rotation applied to -Y: the same axis the generated episode's truth calls `gaze`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from services.analytics.config import GazeConfig
from services.analytics.gaze.face_pose import canonical_faces, face_head_rotation
from services.humans import skeleton
from services.humans.body.anny import AnnyBody
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.cameras import Camera
from shared.contracts.analytics import GazeSource
from shared.contracts.humans import PersonFit

HEAD_FORWARD = np.array([0.0, -1.0, 0.0])  # in the canonical body frame
EYES = tuple(skeleton.joints("left_eye", "right_eye"))


def head_rotations(body: AnnyBody, fits: Sequence[PersonFit]) -> np.ndarray:
    """[N,3,3] world rotation of each fit's head bone (root orientation times the head's skinning rotation)."""
    if not fits:
        return np.zeros((0, 3, 3))
    shapes = np.array([f.params.shape for f in fits], dtype=float)
    unique, inverse = np.unique(shapes, axis=0, return_inverse=True)  # a track's fits share one shape
    dtype = body.dtype
    with torch.no_grad():
        state = body.shape_state(torch.as_tensor(unique, dtype=dtype)).index(torch.as_tensor(inverse.reshape(-1)))
        pose = torch.as_tensor(np.array([f.params.pose for f in fits]), dtype=dtype)
        head = body.bone_rotation(state, pose, "head")
        root = rotvec_to_rotmat(torch.as_tensor(np.array([f.params.orient for f in fits]), dtype=dtype))
        return (root @ head).double().numpy()


def gaze_rays(body: AnnyBody, fits: Sequence[PersonFit], cameras: Sequence[Camera], conf: GazeConfig
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[GazeSource]]:
    """(origins [N,3], unit directions [N,3], confidences [N], sources) of the fits seen by `cameras` (one each), in
    the frame of their joints_world. The confidence is the mean detection confidence of the face keypoints (nose,
    eyes, ears). With `conf.face_pnp`, where four or more face keypoints are seen the face's own PnP head
    (face_pose.py) is blended in with weight `conf.face_weight`."""
    if not fits:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), []
    heads = head_rotations(body, fits)
    directions = heads @ HEAD_FORWARD
    sources: list[GazeSource] = ["body_head"] * len(fits)
    if conf.face_pnp:
        faces = canonical_faces(body, fits)
        for i, (fit, camera) in enumerate(zip(fits, cameras)):
            face = face_head_rotation(faces[i], fit, camera, heads[i], conf.face_min_confidence, conf.face_max_error_px)
            if face is not None:
                directions[i] = (1 - conf.face_weight) * directions[i] + conf.face_weight * (face @ HEAD_FORWARD)
                sources[i] = "fused" if conf.face_weight < 1 else "face_pnp"
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.array([np.asarray(f.joints_world)[list(EYES)].mean(0) for f in fits])
    confidence = np.array([np.clip(np.asarray(f.keypoints)[list(skeleton.FACE), 2].mean(), 0.0, 1.0) for f in fits])
    return origins, directions, confidence, sources
