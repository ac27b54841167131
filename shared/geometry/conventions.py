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


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]), roll: float = 0.0
            ) -> np.ndarray:
    """OpenCV camera-to-world 4x4 (x right, y down, z forward) at `eye` looking at `target`; `up` is the
    world's up direction, `roll` turns the camera about its viewing axis (radians)."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = eye
    return m
