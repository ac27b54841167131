"""Camera axis conventions. OpenCV/COLMAP: x right, y down, z forward. OpenGL/nerfstudio: x right, y up, z back."""

from __future__ import annotations

import numpy as np

# Right-multiplying a camera-to-world matrix by this flips the camera's y and z axes (its own inverse).
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl_c2w(c2w: np.ndarray) -> np.ndarray:
    return np.asarray(c2w, dtype=float) @ OPENCV_TO_OPENGL


def opengl_to_opencv_c2w(c2w: np.ndarray) -> np.ndarray:
    return np.asarray(c2w, dtype=float) @ OPENCV_TO_OPENGL


def project(K: np.ndarray, c2w: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] and camera-space depth z [N] of world points [N, 3] seen by an OpenCV camera (K 3x3,
    camera-to-world 4x4). Points at z <= 0 are behind the camera: their pixels are meaningless (inf or nan at 0)."""
    c2w = np.asarray(c2w, dtype=float)
    cam = (np.asarray(points, dtype=float).reshape(-1, 3) - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam @ np.asarray(K, dtype=float).T)[:, :2] / z[:, None]
    return uv, z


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


def mean_camera_up(c2ws_opencv: np.ndarray) -> np.ndarray:
    """World up as the mean of the cameras' up vectors (-y of each OpenCV camera) [N, 4, 4], unit length."""
    up = -np.asarray(c2ws_opencv, dtype=float)[:, :3, 1].mean(axis=0)
    norm = np.linalg.norm(up)
    if norm < 1e-9:
        raise ValueError("the cameras' up vectors cancel out: no up direction")
    return up / norm


def rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3x3) taking direction `a` onto direction `b`."""
    a = np.asarray(a, dtype=float) / np.linalg.norm(a)
    b = np.asarray(b, dtype=float) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-12:  # opposite: half a turn about any axis orthogonal to a
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def level_camera_up(c2ws_opencv: np.ndarray, min_spread: float = 0.05) -> np.ndarray:
    """World up for cameras kept level (no roll, as a film camera is): the direction perpendicular to every camera's
    right axis (+x), which their pitch does not tip the way it tips `mean_camera_up`. Where the right axes barely
    differ (relative spread under `min_spread`: the cameras all face one way) it is the mean up made perpendicular
    to their mean right axis."""
    c2ws = np.asarray(c2ws_opencv, dtype=float)
    rights = c2ws[:, :3, 0]
    mean_up = mean_camera_up(c2ws)
    _, s, vt = np.linalg.svd(rights, full_matrices=False)
    if len(s) == 3 and s[1] >= min_spread * s[0]:
        up = vt[2]
    else:
        right = rights.mean(axis=0) / np.linalg.norm(rights.mean(axis=0))
        up = mean_up - (mean_up @ right) * right
    up = up / np.linalg.norm(up)
    return up if up @ mean_up > 0 else -up


def floor_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal unit axes (e1, e2, up right-handed): e1 is the world axis least aligned with up, made
    horizontal (with z up: x and y). The analytics' top-down map and azimuths use them; the humans stage's support
    grid (services/humans/fit/support.py::_basis) uses the same pair turned by -90 deg about up: (e2, -e1)."""
    axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = axis - (axis @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)
