"""Writers for what the SfM stage produces: our cameras.json and the formats existing tools open."""

from __future__ import annotations

import numpy as np

from services.sfm.colmap import ColmapResult, ImageResult
from shared.contracts.cameras import CamerasFile, CameraFrame
from shared.contracts.frames import FrameIndex
from shared.geometry.conventions import c2w_from_cam_from_world, opencv_to_opengl_c2w


def cameras_from_result(result: ColmapResult, index: FrameIndex) -> CamerasFile:
    return cameras_from_images(result.images, index)


def cameras_from_images(images: list[ImageResult], index: FrameIndex) -> CamerasFile:
    by_name = {im.name: im for im in images}
    frames = []
    for rec in index.frames:
        im = by_name.get(rec.image_name)
        registered = bool(im and im.registered)
        frames.append(CameraFrame(
            image_name=rec.image_name, width=rec.width, height=rec.height,
            intrinsics=im.intrinsics if registered else None,
            camtoworld=c2w_from_cam_from_world(np.asarray(im.cam_from_world)).tolist() if registered else None,
            registered=registered, shot=rec.shot, time_s=rec.time_s,
            reprojection_error_px=im.reprojection_error_px if registered else None,
        ))
    return CamerasFile(frames=frames)


def robust_bbox(points: np.ndarray, percentile: float = 1.0) -> np.ndarray:
    """2x3 [min, max] of the points between the given lower/upper percentiles (drops stray points)."""
    if len(points) == 0:
        raise ValueError("no points to bound")
    return np.stack([np.percentile(points, percentile, axis=0), np.percentile(points, 100 - percentile, axis=0)])


def sitcoms3d_release(cameras: CamerasFile, points: np.ndarray) -> dict:
    """cameras.json of the sitcoms3D data release: NeRF cameras = (point_cloud_transform @ COLMAP cameras) / scale.

    Their camtoworld is in OpenGL axes (right, up, back). Their point_cloud_transform was an axis-aligning rigid
    transform made by hand; ours aligns the sparse cloud's principal axes and centres it. scale_factor makes the
    bounding box diagonal 5, as theirs does ("farthest distance is 5").
    """
    reg = cameras.registered()
    centres = np.array([f.c2w()[:3, 3] for f in reg])
    cloud = points if len(points) >= 10 else centres
    centre = np.median(cloud, axis=0)
    _, _, vt = np.linalg.svd(cloud - centre, full_matrices=False)
    rot = vt if np.linalg.det(vt) > 0 else vt * np.array([[1], [1], [-1]])
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = -rot @ centre
    moved_cloud = cloud @ rot.T + transform[:3, 3]
    moved_centres = centres @ rot.T + transform[:3, 3]
    box = robust_bbox(moved_cloud)
    box = np.stack([np.minimum(box[0], moved_centres.min(0)), np.maximum(box[1], moved_centres.max(0))])
    scale = float(np.linalg.norm(box[1] - box[0]) / 5.0) or 1.0
    frames = []
    for f in reg:
        c2w = transform @ opencv_to_opengl_c2w(f.c2w())
        c2w[:3, 3] /= scale
        frames.append({"image_name": f.image_name, "intrinsics": f.intrinsics, "camtoworld": c2w.tolist()})
    return {"bbox": (box / scale).tolist(), "point_cloud_transform": transform.tolist(), "scale_factor": scale,
            "frames": frames}


def nerfstudio_transforms(cameras: CamerasFile, image_prefix: str = "frames/") -> dict:
    """nerfstudio / instant-ngp transforms.json (OpenGL axes), per-frame intrinsics, no distortion."""
    frames = []
    for f in cameras.registered():
        k = f.K()
        frames.append({
            "file_path": image_prefix + f.image_name, "transform_matrix": opencv_to_opengl_c2w(f.c2w()).tolist(),
            "fl_x": k[0, 0], "fl_y": k[1, 1], "cx": k[0, 2], "cy": k[1, 2], "w": f.width, "h": f.height,
        })
    return {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
