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


Z_UP = np.array([0.0, 0.0, 1.0])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = Z_UP, roll: float = 0.0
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


def level_camera_up(c2ws_opencv: np.ndarray, min_spread: float = 0.2) -> np.ndarray | None:
    """Gravity's up from cameras kept level (no roll), as film cameras are [N, 4, 4]: each one's right axis (+x) is
    horizontal however it pitches, so up is the direction most perpendicular to all of them (least squares), signed
    by their mean image up. None where the right axes do not span the horizontal (their second singular value per
    camera under `min_spread`: 0.2 is about 23 deg of yaw between two cameras): one viewing direction leaves its
    pitch open, and a roll error grows by about 1 / spread."""
    c2ws = np.asarray(c2ws_opencv, dtype=float)
    if not len(c2ws):
        return None
    # full_matrices: with two cameras vt[-1] must still be the normal of their right axes' plane, not in it
    _, s, vt = np.linalg.svd(c2ws[:, :3, 0], full_matrices=True)
    if len(s) < 2 or s[1] / np.sqrt(len(c2ws)) < min_spread:
        return None
    up = vt[-1]
    return up if up @ mean_camera_up(c2ws) > 0 else -up


def camera_up(c2ws_opencv: np.ndarray, level: bool = True) -> np.ndarray:
    """World up from the cameras [N, 4, 4], the one rule every stage uses: with `level`, `level_camera_up` where the
    cameras' directions span the horizontal, else their mean up made perpendicular to their mean right axis (it
    still tilts by their mean pitch: facing one way, pitch is not observable); without, the mean up
    (`mean_camera_up`, which tilts by the mean pitch however the cameras face)."""
    c2ws = np.asarray(c2ws_opencv, dtype=float)
    mean_up = mean_camera_up(c2ws)
    if not level:
        return mean_up
    found = level_camera_up(c2ws)
    if found is not None:
        return found
    right = c2ws[:, :3, 0].mean(axis=0)
    if np.linalg.norm(right) < 1e-6:  # cameras facing each other: their right axes cancel, and tell nothing
        return mean_up
    right /= np.linalg.norm(right)
    up = mean_up - (mean_up @ right) * right
    return up / np.linalg.norm(up)


def floor_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal unit axes (e1, e2, up right-handed): e1 is the world axis least aligned with up, made
    horizontal (with z up: x and y). The analytics' top-down map and azimuths use them; the humans stage's support
    grid (services/humans/fit/support.py::_basis) uses the same pair turned by -90 deg about up: (e2, -e1)."""
    axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = axis - (axis @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)
