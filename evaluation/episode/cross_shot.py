"""Monocular fits judged from the other side of a shot change (the paper's cross-shot PCK), and fits written in
their own camera frame brought into the world.

Cross-shot PCK@0.5: a fit of frame t (shot S) is projected with the estimated camera of the frame on the other
side of S's shot change (the next shot's first frame; the last shot: the previous shot's last frame) and scored
against the truth's joints of the same instant projected with that frame's true camera, within half the true
torso size there (evaluation/humans/metrics.pck). On TV footage the paper can only compare with the people of
frame t+1, who have moved; the generated truth lets the same instant be used, so the figure measures the fit's
3D placement alone. Joints projecting outside the other image or behind its camera are not counted.

Pelvis distance error: |fitted - true| distance of the pelvis from the frame's own camera, metres of the truth
(after the camera alignment's scale)."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from evaluation.episode.score import HIP_L, HIP_R, _nan_none, truth_matches
from evaluation.humans.metrics import mpjpe, pck, torso_size
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.geometry.similarity import Similarity
from shared.synthetic.render import PinholeCamera


class CrossShotScore(BaseModel):
    method: str
    fits: int  # fits of this method on registered frames
    matched: int  # of them, matched to a true person
    scored: int  # of them, with a torso seen from the other side of the shot change
    pck_at_0_5: float | None = None
    joints_counted: int = 0
    pelvis_distance_error_cm: float | None = None  # median
    mpjpe_mm: float | None = None  # aligned world, mean


def fits_in_world(humans: HumansFile, estimated: CamerasFile, camera_frame_methods: frozenset[str]) -> HumansFile:
    """A copy where the fits of `camera_frame_methods` (fits made without the calibrated camera: their
    `joints_world` hold camera-frame joints) are moved into the SfM world through their frame's estimated camera."""
    if not camera_frame_methods:
        return humans
    cams = estimated.by_name()
    frames = []
    for fh in humans.frames:
        cam = cams.get(fh.image_name)
        people = []
        for p in fh.people:
            if p.method in camera_frame_methods and cam is not None and cam.registered and cam.camtoworld is not None:
                c2w = cam.c2w()
                world = np.asarray(p.joints_world) @ c2w[:3, :3].T + c2w[:3, 3]
                p = p.model_copy(update={"joints_world": world.tolist()})
            people.append(p)
        frames.append(fh.model_copy(update={"people": people}))
    return humans.model_copy(update={"frames": frames})


def _other_side(truth: SyntheticTruth) -> dict[str, str]:
    """Frame name -> the frame across its shot's nearest cut (next shot's first frame, else previous shot's last)."""
    out = {}
    shots = truth.shots
    for k, shot in enumerate(shots):
        target = shots[k + 1].first_frame if k + 1 < len(shots) else (shots[k - 1].last_frame if k else None)
        if target is None:
            continue
        for f in truth.frames:
            if f.shot == shot.shot:
                out[f.image_name] = target
    return out


def score_cross_shot(humans: HumansFile, estimated: CamerasFile, truth: SyntheticTruth, sim: Similarity,
                     method: str = "monocular", alpha: float = 0.5) -> CrossShotScore:
    """Cross-shot PCK, pelvis distance error and MPJPE of the fits of `method` (module docstring); `humans` with
    every fit's joints in the SfM world (see fits_in_world), `sim` SfM world -> truth."""
    est, true_cams = estimated.by_name(), truth.cameras.by_name()
    other = _other_side(truth)
    fits = matched = 0
    preds, gts, seen, dist_err, pairs = [], [], [], [], []
    for fh in humans.frames:
        frame = truth.frame(fh.image_name)
        cam_own = est.get(fh.image_name)
        if frame is None or cam_own is None or not cam_own.registered:
            continue
        mine = [(d, p) for d, p in enumerate(fh.people) if p.method == method]
        fits += len(mine)
        found = truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people])
        centre = true_cams[fh.image_name].c2w()[:3, 3]
        target = other.get(fh.image_name)
        for d, fit in mine:
            if d not in found:
                continue
            matched += 1
            person = found[d]
            joints = sim.apply(np.asarray(fit.joints_world))
            gt = np.asarray(person.joints_world)
            pairs.append((joints, gt))
            pel, pel_gt = joints[[HIP_L, HIP_R]].mean(0), gt[[HIP_L, HIP_R]].mean(0)
            dist_err.append(abs(np.linalg.norm(pel - centre) - np.linalg.norm(pel_gt - centre)))
            if target is None or target not in est or not est[target].registered:
                continue
            uv_pred, _ = PinholeCamera.from_frame(est[target]).project(np.asarray(fit.joints_world))
            true_cam = PinholeCamera.from_frame(true_cams[target])
            uv_gt, z = true_cam.project(gt)
            inside = (z > 0.05) & (uv_gt[:, 0] >= 0) & (uv_gt[:, 0] < true_cam.width) & (uv_gt[:, 1] >= 0) & \
                (uv_gt[:, 1] < true_cam.height)
            preds.append(np.nan_to_num(uv_pred, nan=-1e6)), gts.append(uv_gt), seen.append(inside.astype(float))
    value, joints = pck(np.array(preds), np.array(gts), np.array(seen), alpha) if preds else (float("nan"), 0)
    scored = sum(1 for g, c in zip(gts, seen) if _torso_seen(g, c))
    out = CrossShotScore(method=method, fits=fits, matched=matched, scored=scored,
                         pck_at_0_5=_nan_none(value), joints_counted=joints)
    if pairs:
        pred, gt = np.array([p for p, _ in pairs]), np.array([g for _, g in pairs])
        out.mpjpe_mm = _nan_none(1000 * np.nanmean(mpjpe(pred, gt)))
        out.pelvis_distance_error_cm = float(100 * np.median(dist_err))
    return out


def _torso_seen(gt2d: np.ndarray, conf: np.ndarray) -> bool:
    ref = torso_size(gt2d, conf)
    return bool(np.isfinite(ref) and ref > 0)
