"""The gaze ray of a fitted person: from the midpoint of the eyes along the head bone's forward axis.

The canonical anny body faces -Y (services/humans/body/interface.py), so the head's forward is the head bone's
posed rotation applied to -Y: the same axis the generated episode's truth calls `gaze`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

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
from shared.geometry.conventions import rotation_taking

HEAD_FORWARD = np.array([0.0, -1.0, 0.0])  # in the canonical body frame
EYES = tuple(skeleton.joints("left_eye", "right_eye"))
FRONT_OF_FACE = tuple(skeleton.joints("nose", "left_eye", "right_eye"))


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


def _face_seen(fit: PersonFit, min_confidence: float) -> bool:
    kp = np.asarray(fit.keypoints)
    return bool(np.all(kp[list(FRONT_OF_FACE), 2] >= min_confidence))


def _mirrored(head: np.ndarray, camera: Camera, origin: np.ndarray, towards: bool) -> np.ndarray:
    """The head turned, where it faces away from the camera (`towards`; else where it faces the camera), to its
    mirror image through the plane perpendicular to the camera's ray: the same picture (the monocular front/back
    ambiguity), now facing the other way."""
    ray = origin - camera.center
    ray /= np.linalg.norm(ray)
    d = head @ HEAD_FORWARD
    if (d @ ray <= 0) == towards:
        return head
    return rotation_taking(d, d - 2 * (d @ ray) * ray) @ head


def _plausible(d: np.ndarray, camera: Camera, origin: np.ndarray, max_elevation_deg: float) -> bool:
    """Faces the camera, and no steeper than `max_elevation_deg` from the image's horizontal."""
    ray = origin - camera.center
    up = -camera.R[1]
    return bool(d @ ray < 0 and abs(d @ up) <= np.sin(np.radians(max_elevation_deg)))


class GazeRays(NamedTuple):
    origins: np.ndarray  # [N,3]
    directions: np.ndarray  # [N,3] unit
    confidence: np.ndarray  # [N]
    sources: list[GazeSource]
    face: np.ndarray  # [N] int: 1 the face is seen, -1 the face detector found none, 0 not known


def gaze_rays(body: AnnyBody, fits: Sequence[PersonFit], cameras: Sequence[Camera], conf: GazeConfig) -> GazeRays:
    """The gaze rays of the fits seen by `cameras` (one each), in the frame of their joints_world. The confidence
    is the fit's `face_score` where it has one (and `conf.face_detector` is on), else the mean detection confidence
    of the face keypoints: BlazePose reports the face keypoints at about 1 on a head seen from behind too, so their
    confidence says nothing of the ray's error (rank correlation 0.02 and 0.03 on two generated episodes), while
    the face score does (0.63 and 0.73): a face found gives the head's turn, none gives only the back of the head.

    Each fit's `face_score` (the humans stage's face detector around its head, services/persons/face.py; None: not
    looked at), read with `conf.face_detector`: a face found (>= `conf.face_detector_score`) is seen; none found:
    the person faces away from the camera, and a fitted head facing it is mirrored away. Not looked at: the face is
    seen where the front of the face (nose and both eyes) is detected among the keypoints, and nothing is said
    where it is not.

    Where the face is seen, the person faces the camera: a fitted head facing away
    is mirrored towards it (`_mirrored`), and with `conf.face_pnp` the face's own PnP head (face_pose.py),
    started from it, is blended in with weight `conf.face_weight` when it faces the camera within
    `conf.face_max_elevation_deg` of level."""
    if not fits:
        return GazeRays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), [], np.zeros(0, int))
    heads = head_rotations(body, fits)
    seen = np.zeros(len(fits), int)
    origins = np.array([np.asarray(f.joints_world)[list(EYES)].mean(0) for f in fits])
    sources: list[GazeSource] = ["body_head"] * len(fits)
    faces = canonical_faces(body, fits) if conf.face_pnp else None
    for i, (fit, camera) in enumerate(zip(fits, cameras)):
        score = fit.face_score if conf.face_detector else None
        if score is not None and score < conf.face_detector_score:
            heads[i] = _mirrored(heads[i], camera, origins[i], towards=False)
            seen[i] = -1
            continue
        if score is None and not _face_seen(fit, conf.face_min_confidence):
            continue
        seen[i] = 1
        heads[i] = _mirrored(heads[i], camera, origins[i], towards=True)
        if faces is None:
            continue
        face = face_head_rotation(faces[i], fit, camera, heads[i], conf.face_min_confidence, conf.face_max_error_px)
        if face is not None and _plausible(face @ HEAD_FORWARD, camera, origins[i], conf.face_max_elevation_deg):
            heads[i] = face if conf.face_weight == 1 else heads[i]
            sources[i] = "face_pnp" if conf.face_weight == 1 else "fused"
            if conf.face_weight < 1:
                blend = (1 - conf.face_weight) * (heads[i] @ HEAD_FORWARD) + conf.face_weight * (face @ HEAD_FORWARD)
                heads[i] = rotation_taking(heads[i] @ HEAD_FORWARD, blend) @ heads[i]
    directions = heads @ HEAD_FORWARD
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    confidence = np.array([f.face_score if conf.face_detector and f.face_score is not None
                           else np.clip(np.asarray(f.keypoints)[list(skeleton.FACE), 2].mean(), 0.0, 1.0)
                           for f in fits])
    return GazeRays(origins, directions, confidence, sources, seen)
