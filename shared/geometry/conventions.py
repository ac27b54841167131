"""Camera axis conventions. OpenCV/COLMAP: x right, y down, z forward. OpenGL/nerfstudio: x right, y up, z back."""

from __future__ import annotations

import numpy as np

# Right-multiplying a camera-to-world matrix by this flips the camera's y and z axes (its own inverse).
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl_c2w(c2w: np.ndarray) -> np.ndarray:
    return np.asarray(c2w, dtype=float) @ OPENCV_TO_OPENGL


def opengl_to_opencv_c2w(c2w: np.ndarray) -> np.ndarray:
    return np.asarray(c2w, dtype=float) @ OPENCV_TO_OPENGL


def c2w_from_cam_from_world(cam_from_world: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world from a 3x4 (or 4x4) world-to-camera [R|t]."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(cam_from_world, dtype=float)[:3, :4]
    return np.linalg.inv(m)
