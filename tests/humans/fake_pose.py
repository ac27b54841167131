"""A stand-in for BlazePose's graph in model-free tests: the frame encodes each pixel's position (red = x,
green = y, blue = 0), so the fake finds where a crop lies in the frame and answers with set landmarks given
in frame pixels."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from services.humans.keypoints.crops import NEUTRAL_GREY

BLAZEPOSE = {
    "nose": 0, "left_eye": 2, "right_eye": 5, "left_ear": 7, "right_ear": 8, "left_shoulder": 11, "right_shoulder": 12,
    "left_elbow": 13, "right_elbow": 14, "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
    "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28, "left_heel": 29, "right_heel": 30,
    "left_foot": 31, "right_foot": 32,
}
HEAD = ("nose", "left_eye", "right_eye", "left_ear", "right_ear")
ARMS = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
LEGS = ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
        "left_foot", "right_foot")


def position_frame(width: int, height: int) -> np.ndarray:
    """RGB uint8 [height, width, 3] with red = x, green = y (both < 256), blue = 0."""
    assert width <= 256 and height <= 256
    y, x = np.mgrid[:height, :width]
    return np.stack([x, y, np.zeros_like(x)], -1).astype(np.uint8)


def landmarks(points: dict[str, tuple[float, float]], visibility: float = 0.9,
              rest: tuple[float, float] = (0.0, 0.0), rest_visibility: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """33 BlazePose landmarks [33,2] (frame pixels) and visibilities: `points` by name, the others at `rest`."""
    xy = np.tile(np.asarray(rest, float), (33, 1))
    vis = np.full(33, rest_visibility)
    for name, p in points.items():
        xy[BLAZEPOSE[name]], vis[BLAZEPOSE[name]] = p, visibility
    return xy, vis


def standing(x: float, top: float, height: float) -> dict[str, tuple[float, float]]:
    """An upright body facing the camera (its left on the image right), centred on `x`, head at `top`."""
    shape = {  # fractions of the height: (x from the centre line, y from the top)
        "nose": (0, 0.08), "left_eye": (0.02, 0.06), "right_eye": (-0.02, 0.06), "left_ear": (0.05, 0.07),
        "right_ear": (-0.05, 0.07), "left_shoulder": (0.12, 0.2), "right_shoulder": (-0.12, 0.2),
        "left_elbow": (0.16, 0.36), "right_elbow": (-0.16, 0.36), "left_wrist": (0.18, 0.5), "right_wrist": (-0.18, 0.5),
        "left_hip": (0.08, 0.52), "right_hip": (-0.08, 0.52), "left_knee": (0.09, 0.74), "right_knee": (-0.09, 0.74),
        "left_ankle": (0.09, 0.95), "right_ankle": (-0.09, 0.95), "left_heel": (0.08, 0.97),
        "right_heel": (-0.08, 0.97), "left_foot": (0.12, 0.99), "right_foot": (-0.12, 0.99),
    }
    return {name: (x + dx * height, top + dy * height) for name, (dx, dy) in shape.items()}


def shown(crop: np.ndarray, x0: int, y0: int, point: tuple[float, float]) -> bool:
    """Whether the frame pixel `point` lies in the crop (at x0, y0) and is not masked grey."""
    col, row = int(point[0]) - x0, int(point[1]) - y0
    inside = 0 <= row < crop.shape[0] and 0 <= col < crop.shape[1]
    return inside and crop[row, col, 2] != NEUTRAL_GREY


class FakePoseGraph:
    """Answers every `process(crop)` with `answer(crop, x0, y0)` (the crop and where it lies in the frame;
    landmarks in frame pixels, or None: nobody found) mapped into the crop; records each crop and its origin."""

    def __init__(self, answer) -> None:
        self.answer = answer
        self.crops: list[np.ndarray] = []
        self.origins: list[tuple[int, int]] = []

    def process(self, crop: np.ndarray):
        unmasked = np.argwhere(crop[..., 2] != NEUTRAL_GREY)
        row, col = unmasked[0] if len(unmasked) else (0, 0)
        x0, y0 = int(crop[row, col, 0]) - int(col), int(crop[row, col, 1]) - int(row)
        self.crops.append(crop.copy())
        self.origins.append((x0, y0))
        found = self.answer(crop, x0, y0)
        if found is None:
            return SimpleNamespace(pose_landmarks=None)
        xy, vis = found
        h, w = crop.shape[:2]
        marks = [SimpleNamespace(x=(p[0] - x0) / w, y=(p[1] - y0) / h, visibility=float(v)) for p, v in zip(xy, vis)]
        return SimpleNamespace(pose_landmarks=SimpleNamespace(landmark=marks))

    def close(self) -> None:
        pass

    def greyed(self, call: int, region) -> bool:
        """Whether every pixel of the frame region (x0, y0, x1, y1) inside crop `call` was masked grey."""
        x0, y0 = self.origins[call]
        crop = self.crops[call]
        rx0, ry0, rx1, ry1 = (int(v) for v in region)
        part = crop[max(ry0 - y0, 0):max(ry1 - y0, 0), max(rx0 - x0, 0):max(rx1 - x0, 0)]
        return part.size == 0 or bool((part == NEUTRAL_GREY).all())
