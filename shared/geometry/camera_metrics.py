"""Accuracy of estimated cameras against reference cameras, after a similarity alignment of the centres."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel

from shared.geometry.similarity import Similarity, umeyama


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    cos = (np.trace(r_a.T @ r_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


class CameraErrors(BaseModel):
    matched: int
    median_rotation_deg: float
    median_center_error: float  # in reference units
    median_center_error_pct_of_spread: float  # % of the largest distance between reference camera centres
    median_focal_error_pct: float
    max_rotation_deg: float
    per_frame: dict[str, dict[str, float]]


def compare_cameras(est_c2w: dict[str, np.ndarray], ref_c2w: dict[str, np.ndarray],
                    est_focal: dict[str, float] | None = None, ref_focal: dict[str, float] | None = None
                    ) -> tuple[CameraErrors, Similarity]:
    """Both dicts map frame name → 4x4 camera-to-world in the SAME axis convention (OpenCV here)."""
    names = sorted(set(est_c2w) & set(ref_c2w))
    if len(names) < 3:
        raise ValueError(f"need at least 3 common frames to align, got {len(names)}")
    est_c = np.array([est_c2w[n][:3, 3] for n in names])
    ref_c = np.array([ref_c2w[n][:3, 3] for n in names])
    sim = umeyama(est_c, ref_c)
    aligned = sim.apply(est_c)
    spread = float(max(np.linalg.norm(ref_c[:, None] - ref_c[None], axis=-1).max(), 1e-12))
    per: dict[str, dict[str, float]] = {}
    for i, n in enumerate(names):
        rot_err = rotation_angle_deg(sim.rotation @ est_c2w[n][:3, :3], ref_c2w[n][:3, :3])
        entry = {"rotation_deg": rot_err, "center_error": float(np.linalg.norm(aligned[i] - ref_c[i]))}
        if est_focal and ref_focal and n in est_focal and n in ref_focal:
            entry["focal_error_pct"] = 100.0 * abs(est_focal[n] - ref_focal[n]) / ref_focal[n]
        per[n] = entry
    rot = np.array([p["rotation_deg"] for p in per.values()])
    cen = np.array([p["center_error"] for p in per.values()])
    foc = np.array([p["focal_error_pct"] for p in per.values() if "focal_error_pct" in p])
    errors = CameraErrors(
        matched=len(names), median_rotation_deg=float(np.median(rot)), median_center_error=float(np.median(cen)),
        median_center_error_pct_of_spread=float(100.0 * np.median(cen) / spread),
        median_focal_error_pct=float(np.median(foc)) if len(foc) else float("nan"),
        max_rotation_deg=float(rot.max()), per_frame=per,
    )
    return errors, sim


def compare_camera_files(est, ref) -> tuple[CameraErrors, Similarity]:
    """compare_cameras for two CamerasFile (shared.contracts.cameras), matched by image name."""
    est_reg = {f.image_name: f for f in est.registered()}
    ref_reg = {f.image_name: f for f in ref.registered()}
    return compare_cameras(
        {n: f.c2w() for n, f in est_reg.items()}, {n: f.c2w() for n, f in ref_reg.items()},
        {n: float(f.K()[0, 0]) for n, f in est_reg.items()}, {n: float(f.K()[0, 0]) for n, f in ref_reg.items()},
    )
