"""The sparse points of a COLMAP text model (`sfm/model/text/`) with their tracks: which images saw each point.
Plain parsing, no pycolmap: the NeRF stage reads it for its sparse depth rays."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.errors import InputError


@dataclass(frozen=True)
class SparseTracks:
    """Points [P, 3] (the model's world), their mean reprojection error (px), and one row per observation:
    `obs_point[k]` was seen in image `image_names[obs_image[k]]`."""

    points: np.ndarray  # [P, 3] float64
    errors: np.ndarray  # [P] float64
    image_names: list[str]
    obs_point: np.ndarray  # [O] int64 into points
    obs_image: np.ndarray  # [O] int64 into image_names

    def track_lengths(self) -> np.ndarray:
        return np.bincount(self.obs_point, minlength=len(self.points))


def _data_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise InputError(f"COLMAP text model file not found: {path}")
    return [line for line in path.read_text().splitlines() if line and not line.startswith("#")]


def read_sparse_tracks(text_dir: Path) -> SparseTracks:
    """`images.txt` (its pose lines: id → name; the 2D points are not needed) and `points3D.txt`
    (`POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)`)."""
    text_dir = Path(text_dir)
    names: dict[int, str] = {}
    lines = _data_lines(text_dir / "images.txt")
    for line in lines[0::2]:  # two lines per image; the POINTS2D line may be empty, so count on the pose line
        parts = line.split()
        if len(parts) < 10:
            raise InputError(f"images.txt: a pose line needs 10 fields, got {line[:80]!r}")
        names[int(parts[0])] = parts[9]
    image_ids = sorted(names)
    row_of = {i: r for r, i in enumerate(image_ids)}
    points, errors, obs_point, obs_image = [], [], [], []
    for line in _data_lines(text_dir / "points3D.txt"):
        parts = line.split()
        track = np.asarray(parts[8:], dtype=np.int64).reshape(-1, 2)[:, 0]
        p = len(points)
        points.append([float(v) for v in parts[1:4]])
        errors.append(float(parts[7]))
        seen = [row_of[i] for i in np.unique(track) if int(i) in row_of]
        obs_point.extend([p] * len(seen))
        obs_image.extend(seen)
    return SparseTracks(
        points=np.asarray(points, dtype=np.float64).reshape(-1, 3), errors=np.asarray(errors, dtype=np.float64),
        image_names=[names[i] for i in image_ids], obs_point=np.asarray(obs_point, dtype=np.int64),
        obs_image=np.asarray(obs_image, dtype=np.int64))
