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


def _data_lines(path: Path, keep_empty: bool = False) -> list[tuple[int, str]]:
    """(line number, line) of a model file, its `#` header left out (and empty lines, unless `keep_empty`)."""
    if not path.is_file():
        raise InputError(f"COLMAP text model file not found: {path}")
    return [(n, line) for n, line in enumerate(path.read_text().splitlines(), 1)
            if not line.startswith("#") and (keep_empty or line.strip())]


def _image_names(path: Path) -> dict[int, str]:
    """Image id -> name from images.txt: two lines per image, the pose line and the POINTS2D line, which is empty
    for an image with no 2D points (so empty lines count)."""
    names: dict[int, str] = {}
    for n, line in _data_lines(path, keep_empty=True)[0::2]:
        parts = line.split(maxsplit=9)  # the name keeps its own spaces
        if len(parts) < 10 or not parts[0].isdigit():
            raise InputError(f"{path.name} line {n}: a pose line needs an image id and 10 fields, got {line[:80]!r}")
        names[int(parts[0])] = parts[9]
    return names


def read_sparse_tracks(text_dir: Path) -> SparseTracks:
    """`images.txt` (its pose lines: id → name; the 2D points are not needed) and `points3D.txt`
    (`POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)`). A malformed line is an InputError that
    names it."""
    text_dir = Path(text_dir)
    names = _image_names(text_dir / "images.txt")
    image_ids = sorted(names)
    row_of = {i: r for r, i in enumerate(image_ids)}
    points, errors, obs_point, obs_image = [], [], [], []
    for n, line in _data_lines(text_dir / "points3D.txt"):
        parts = line.split()
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise InputError(f"points3D.txt line {n}: needs 8 fields and (image, point) pairs, got {line[:80]!r}")
        try:
            track = np.asarray(parts[8:], dtype=np.int64).reshape(-1, 2)[:, 0]
            xyz, error = [float(v) for v in parts[1:4]], float(parts[7])
        except ValueError as exc:
            raise InputError(f"points3D.txt line {n}: {exc}") from exc
        p = len(points)
        points.append(xyz)
        errors.append(error)
        seen = [row_of[i] for i in np.unique(track) if int(i) in row_of]
        obs_point.extend([p] * len(seen))
        obs_image.extend(seen)
    return SparseTracks(
        points=np.asarray(points, dtype=np.float64).reshape(-1, 3), errors=np.asarray(errors, dtype=np.float64),
        image_names=[names[i] for i in image_ids], obs_point=np.asarray(obs_point, dtype=np.int64),
        obs_image=np.asarray(obs_image, dtype=np.int64))
