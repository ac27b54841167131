"""Removing OpenCV lens distortion (cameras.json `distortion`): pixels and images mapped to the pinhole camera of
the same intrinsics K. Pixel centres follow cameras.json (COLMAP): pixel (u, v) has its centre at (u + 0.5, v + 0.5)."""

from __future__ import annotations

import numpy as np


def undistort_points(points: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixel coordinates [N,2] seen through the distorted lens -> pixels of the pinhole camera K."""
    import cv2

    pts = np.asarray(points, np.float64).reshape(-1, 1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    K = np.asarray(K, float)
    out = cv2.undistortPointsIter(pts, K, np.asarray(dist, float), None, K,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10))
    return out.reshape(-1, 2)


def distort_points(points: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pinhole pixels of K [N,2] -> where the distorted lens puts them (the inverse of `undistort_points`)."""
    import cv2

    K = np.asarray(K, float)
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    rays = np.concatenate([(pts - K[:2, 2]) / np.diag(K)[:2], np.ones((len(pts), 1))], 1)
    out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(dist, float))
    return out.reshape(-1, 2)


def undistort_image(image: np.ndarray, K: np.ndarray, dist: np.ndarray, nearest: bool = False) -> np.ndarray:
    """The image the pinhole camera K would have taken (same size; pixels the lens did not see are 0).
    `nearest`: nearest-neighbour sampling, for masks and labels."""
    import cv2

    h, w = image.shape[:2]
    K = np.asarray(K, float)
    # cv2's maps address pixel centres at integer coordinates: shift K by half a pixel each way.
    half = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    Kc = half @ K
    map_x, map_y = cv2.initUndistortRectifyMap(Kc, np.asarray(dist, float), None, Kc, (w, h), cv2.CV_32FC1)
    return cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def undistort_view(image: np.ndarray, mask: np.ndarray | None, K: np.ndarray, dist: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """A frame and its drop-mask (True = not a training pixel) as the pinhole camera K sees them; pixels outside
    what the lens saw join the mask. Unchanged where `dist` is None (a pinhole camera)."""
    if dist is None:
        return image, mask
    h, w = image.shape[:2]
    seen = undistort_image(np.full((h, w), 255, np.uint8), K, dist, nearest=True) > 0
    dropped = ~seen if mask is None else (undistort_image(np.asarray(mask, np.uint8), K, dist, nearest=True) > 0) | ~seen
    return undistort_image(image, K, dist), dropped
