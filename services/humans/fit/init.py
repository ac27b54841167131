"""Initial roots: from 3D points (a similarity onto the average body), or from one view (depth from the
torso's length, headings about the up axis), and the heading search that keeps the best of them
after a short root-only fit."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.cameras import Camera
from services.humans.fit.config import FitConfig, FitStage
from services.humans.fit.problem import SINGLE, Problem
from services.humans.fit.solvers import fit
from services.humans.fit.support import SupportSurfaces
from shared.geometry.similarity import umeyama


def canonical_frame(canonical_joints: torch.Tensor) -> torch.Tensor:
    """[3,3] columns (left, up, forward) of the body's canonical frame, from its rest joints [23,3]."""
    j = canonical_joints
    lsho, rsho, lhip, rhip = (j[i] for i in skeleton.TORSO)
    up = 0.5 * (lsho + rsho) - 0.5 * (lhip + rhip)
    up = up / up.norm()
    left = (lsho - rsho) + (lhip - rhip)
    left = left - (left @ up) * up
    left = left / left.norm()
    fwd = torch.linalg.cross(left, up)
    return torch.stack([left, up, fwd], 1)


@dataclasses.dataclass(frozen=True)
class RootInit:
    orient: np.ndarray  # [3,3]
    transl: np.ndarray  # [3]
    height: float


def init_from_points(
    model: BodyModel, points: np.ndarray, weights: np.ndarray, height_range: tuple[float, float] = (1.3, 2.05),
    pose: np.ndarray | None = None,
) -> RootInit | None:
    """Root orientation, translation and height from 3D joints [23,3] (NaN = unknown) of one person.

    Aligns the canonical (average-shape) joints, at rest or at `pose` [P,3] (axis-angles: a seated body's joints lie
    closer together than a standing one's, so the rest body's scale would make a sitter short), with a similarity;
    its scale gives the (standing) height. None when fewer than 4 joints (including at least 3 torso joints) are usable.
    """
    ok = np.isfinite(points).all(-1) & (weights > 0)
    if ok.sum() < 4 or ok[list(skeleton.TORSO)].sum() < 3:
        return None
    params = model.zero_params(1)
    if pose is not None:
        params.pose = torch.as_tensor(np.asarray(pose)[None], dtype=params.pose.dtype)
    with torch.no_grad():
        canon = model.forward(params).joints[0].double().numpy()
    w = weights[ok] * np.where(np.isin(np.flatnonzero(ok), skeleton.TORSO), 3.0, 1.0)
    sim = umeyama(canon[ok], points[ok], w)
    s = sim.scale
    if not np.isfinite(s) or s <= 0:
        return None
    h0 = float(model.shape_state(model.default_shape(1)).height[0])
    return RootInit(sim.rotation, sim.translation, float(np.clip(s * h0, *height_range)))


# Joints whose 2D position, put on the floor along its ray, gives a standing body's depth.
CONTACT_JOINTS: tuple[int, ...] = tuple(skeleton.joints("left_ankle", "right_ankle")) + skeleton.FEET


def sole_clearance(model: BodyModel) -> float:
    """How far the average body's lowest joint sits above its lowest vertex, standing at rest (anny: its
    toe joints, 1.5 cm above the sole): where the ground-contact term puts that joint above the floor."""
    with torch.no_grad():
        out = model.forward(model.zero_params(1), vertices="full")
    assert out.vertices is not None
    up = canonical_frame(model.canonical_joints(model.default_shape(1))[0])[:, 1]
    return float((out.joints[0] @ up).min() - (out.vertices[0] @ up).min())


HIPS = skeleton.HIPS
KNEES: tuple[int, ...] = tuple(skeleton.joints("left_knee", "right_knee"))


def seat_clearance(model: BodyModel) -> float:
    """How far the average body's hip joints sit above a seat: at rest, their distance to the back of the thighs
    (the vertices within 3 cm of hip height, behind them), which faces the seat when the thighs are level."""
    with torch.no_grad():
        out = model.forward(model.zero_params(1), vertices="full")
    assert out.vertices is not None
    frame = canonical_frame(model.canonical_joints(model.default_shape(1))[0])
    up, fwd = frame[:, 1], frame[:, 2]
    hip = out.joints[0, list(HIPS)].mean(0)
    v = out.vertices[0] - hip
    near = (v @ up).abs() < 0.03
    return float((-(v[near] @ fwd)).max())


def is_seated(joints: np.ndarray, up: np.ndarray, min_deg: float = 30.0) -> np.ndarray:
    """[N] whether bodies (world joints [N,23,3]) sit: both thighs (hip -> knee) at least `min_deg` from
    pointing down."""
    thigh = joints[:, list(KNEES)] - joints[:, list(HIPS)]  # [N,2,3]
    cos = -(thigh @ up) / np.maximum(np.linalg.norm(thigh, axis=-1), 1e-9)
    return (cos < np.cos(np.deg2rad(min_deg))).all(-1)


def _floor_hits(camera: Camera, keypoints: np.ndarray, conf: np.ndarray, support: SupportSurfaces, canon: np.ndarray,
                canon_up: np.ndarray, clearance: float, min_grazing_deg: float = 2.0) -> dict[int, float]:
    """Seen contact joint -> camera depth along its ray where it meets the floor raised by that joint's rest height
    above the sole (canonical joints [23,3], their up axis; the lowest joint `clearance` above the floor); rays that
    graze or miss the floor are left out."""
    heights = canon @ canon_up
    sole = heights.min() - clearance
    centre = camera.center
    hits = {}
    for k in CONTACT_JOINTS:
        if conf[k] <= 0:
            continue
        ray_c = np.linalg.solve(camera.K, np.array([keypoints[k, 0], keypoints[k, 1], 1.0]))  # z = 1
        ray_w = camera.R.T @ ray_c
        down = float(ray_w @ support.up)
        if down > -np.sin(np.deg2rad(min_grazing_deg)) * np.linalg.norm(ray_w):
            continue
        lam = (support.floor + heights[k] - sole - float(centre @ support.up)) / down
        if lam > 0:
            hits[k] = float(lam)
    return hits


def visible_contacts(camera: Camera, keypoints: np.ndarray, conf: np.ndarray, support: SupportSurfaces,
                     canon: np.ndarray, canon_up: np.ndarray, clearance: float) -> dict[int, float]:
    """`_floor_hits` without the joints whose floor point the set hides from the camera (`SupportSurfaces.hidden`):
    a foot there cannot be seen standing, so its 2D is the detector's guess; none when most of them are hidden
    (the feet are guessed together)."""
    hits = _floor_hits(camera, keypoints, conf, support, canon, canon_up, clearance)
    if not hits or support.matter is None:
        return hits
    ks = list(hits)
    rays = np.stack([np.linalg.solve(camera.K, np.array([keypoints[k, 0], keypoints[k, 1], 1.0])) for k in ks])
    world = np.stack([camera.R.T @ (hits[k] * r - camera.t) for k, r in zip(ks, rays)])
    hidden = support.hidden(camera.center, world)
    if hidden.sum() * 2 >= len(ks):
        return {}
    return {k: hits[k] for k, h in zip(ks, hidden) if not h}


def feet_depth(camera: Camera, keypoints: np.ndarray, conf: np.ndarray, support: SupportSurfaces,
               canon: np.ndarray, canon_up: np.ndarray, clearance: float) -> float | None:
    """Camera depth of the seen feet when they stand on the floor: the median of `visible_contacts`. None when no
    foot is seen (or every seen one is hidden by the set), or the rays graze or miss the floor."""
    hits = visible_contacts(camera, keypoints, conf, support, canon, canon_up, clearance)
    return float(np.median(list(hits.values()))) if hits else None


def contact_flags(model: BodyModel, cameras: Sequence[Camera], keypoints: np.ndarray, conf: np.ndarray,
                  support: SupportSurfaces, clearance: float, shape: torch.Tensor | None = None) -> np.ndarray:
    """[n] 1.0 where detection n shows a foot standing on the support (`visible_contacts` not empty), else 0.0:
    the bodies the ground-contact term holds. `shape` [n,S] (default: the average body) sets the rest heights."""
    out = np.zeros(len(cameras))
    for n, cam in enumerate(cameras):
        if not (conf[n, list(CONTACT_JOINTS)] > 0).any():
            continue
        s = model.default_shape(1) if shape is None else shape[n].reshape(1, -1)
        canon_t = model.canonical_joints(s)[0].double()
        up = canonical_frame(canon_t).numpy()[:, 1]
        out[n] = float(bool(visible_contacts(cam, keypoints[n], conf[n], support, canon_t.numpy(), up, clearance)))
    return out


def monocular_hypotheses(
    model: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    conf: np.ndarray,
    shape: torch.Tensor | None = None,
    n_yaw: int = 4,
    support: SupportSurfaces | None = None,
    clearance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate roots (orientations [H,3,3], translations [H,3], world) from one view.

    Depth where the seen feet meet the floor (`support`, `feet_depth`), else from the least
    foreshortened torso segment and the focal length; up from the 2D torso (image up when the torso
    is not seen); `n_yaw` headings about that up axis, the first facing the camera.
    """
    shape = model.default_shape(1) if shape is None else shape.reshape(1, -1)
    canon_t = model.canonical_joints(shape)[0].double()
    frame = canonical_frame(canon_t).numpy()
    canon = canon_t.numpy()
    ls, rs, lh, rh = skeleton.TORSO
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    seen = conf > 0
    depths = []
    for a, b in ((ls, lh), (rs, rh), (ls, rs), (lh, rh), (ls, rh), (rs, lh)):
        if seen[a] and seen[b]:
            l2 = np.linalg.norm(keypoints[a] - keypoints[b])
            if l2 > 2:
                depths.append(f * np.linalg.norm(canon[a] - canon[b]) / l2)
    if depths:
        depth = float(min(depths))
    else:
        pts = keypoints[seen]
        extent = float(np.ptp(pts[:, 1])) if len(pts) >= 2 else 0.0
        height = float(model.shape_state(shape).height[0])
        depth = f * height / max(extent, 10.0) if extent > 0 else 3.0
    on_floor = None if support is None else feet_depth(camera, keypoints, conf, support, canon, frame[:, 1], clearance)
    depth = float(np.clip(depth if on_floor is None else on_floor, 0.3, 200.0))
    torso_seen = [i for i in skeleton.TORSO if seen[i]]
    used = torso_seen if torso_seen else list(np.flatnonzero(seen))
    centre_2d = keypoints[used].mean(0)
    ray = np.linalg.solve(camera.K, np.array([centre_2d[0], centre_2d[1], 1.0]))
    centre_cam = depth * ray / ray[2]
    up = np.array([0.0, -1.0, 0.0])
    if all(seen[i] for i in skeleton.TORSO):
        vec = 0.5 * (keypoints[ls] + keypoints[rs]) - 0.5 * (keypoints[lh] + keypoints[rh])
        if np.linalg.norm(vec) > 2:
            up = np.array([vec[0], vec[1], 0.0]) / np.linalg.norm(vec)
    toward = np.array([0.0, 0.0, -1.0])
    toward = toward - (toward @ up) * up
    toward /= np.linalg.norm(toward)
    side = np.cross(up, toward)
    c0 = canon[used].mean(0)
    orients, transls = [], []
    for k in range(n_yaw):
        yaw = 2 * np.pi * k / n_yaw
        fwd = np.cos(yaw) * toward + np.sin(yaw) * side
        target = np.stack([np.cross(up, fwd), up, fwd], 1)
        r_cam = target @ frame.T  # canonical -> camera
        root_cam = centre_cam - r_cam @ c0
        orients.append(camera.R.T @ r_cam)
        transls.append(camera.R.T @ (root_cam - camera.t))
    return np.stack(orients), np.stack(transls)


def best_heading(orient: np.ndarray, transl: np.ndarray, energy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lowest-energy heading of each detection from `heading_candidates`: orient [n,3,3], transl [n,3]."""
    rows = np.arange(len(energy))
    pick = energy.argmin(1)
    return orient[rows, pick], transl[rows, pick]


def heading_candidates(
    model: BodyModel,
    cameras: Sequence[Camera],
    keypoints: np.ndarray,
    conf: np.ndarray,
    scale: np.ndarray,
    shape: torch.Tensor,
    config: FitConfig,
    n_yaw: int = 4,
    iters: int = 5,
    support: SupportSurfaces | None = None,
    contact: np.ndarray | None = None,
    clearance: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All `n_yaw` monocular headings of each detection (cameras[n] sees keypoints [n,23,2]) after a short
    root-only fit with the shape [n,1,S] fixed (with the ground-contact term when `support` is given, on the
    detections `contact` [n] marks): orient [n,H,3,3],
    transl [n,H,3] (world) and the root-only fit's energy [n,H] (lower is better)."""
    n, H = len(cameras), n_yaw
    orient = np.zeros((n * H, 1, 3, 3))
    transl = np.zeros((n * H, 1, 3))
    for p in range(n):
        o, t = monocular_hypotheses(model, cameras[p], keypoints[p], conf[p], shape=shape[p, 0], n_yaw=H, support=support,
                                    clearance=clearance)
        orient[p * H : (p + 1) * H, 0] = o
        transl[p * H : (p + 1) * H, 0] = t
    rep = lambda a: np.repeat(a, H, axis=0)[:, None]  # noqa: E731
    prob = Problem.build(
        SINGLE, [[cameras[p]] for p in range(n) for _ in range(H)], rep(keypoints), rep(conf), rep(scale), orient, transl,
        shape.repeat_interleave(H, 0), model.num_pose, dtype=model.dtype, shape_fixed=True, support=support,
        contact=None if contact is None else np.repeat(np.asarray(contact, float), H)[:, None], clearance=clearance,
    )
    res = fit(model, prob, config.model_copy(update={"stages": (FitStage(iters=iters, free=("root",)),)}))
    orient_out = rotvec_to_rotmat(res.params.orient).double().numpy().reshape(n, H, 3, 3)
    return orient_out, res.params.transl.double().numpy().reshape(n, H, 3), res.energy.double().numpy().reshape(n, H)


def rigidly_moved(model: BodyModel, params: BodyParams, R: np.ndarray, t: np.ndarray) -> BodyParams:
    """The same bodies moved by x -> R x + t: the orientation turned by R, the translation set so the joints land
    where the moved joints of `params` are (whatever pivot the model rotates its root about)."""
    dtype = params.orient.dtype
    Rt, tt = torch.as_tensor(R, dtype=dtype), torch.as_tensor(t, dtype=dtype)
    orient = rotmat_to_rotvec(Rt @ rotvec_to_rotmat(params.orient))
    moved = BodyParams(params.pose, orient, params.transl @ Rt.T + tt, params.shape)
    with torch.no_grad():
        want = (model(params.to(model.dtype)).joints.to(dtype) @ Rt.T + tt).mean(1)
        got = model(moved.to(model.dtype)).joints.to(dtype).mean(1)
    return BodyParams(params.pose, orient, moved.transl + want - got, params.shape)
