"""What a gaze ray meets first: another person's head or body, else the set (the NeRF density grid), else nothing."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from services.analytics.config import GazeConfig
from shared.contracts.analytics import GazeTarget
from shared.geometry.density_grid import DensityGrid, ray_termination_depth


@dataclasses.dataclass(frozen=True)
class Candidate:
    """A person a ray may meet: their track, head point and joints (same frame as the ray)."""

    track_id: int
    head: np.ndarray  # [3]
    joints: np.ndarray  # [23,3]
    seen_in: str | None = None  # the frame their position is from, when not the ray's own


@dataclasses.dataclass(frozen=True)
class Candidates:
    """The people a frame's rays may meet, stacked once for all its lookers."""

    people: tuple[Candidate, ...]
    heads: np.ndarray  # [M,3]
    joints: np.ndarray  # [M,23,3]
    tracks: np.ndarray  # [M]

    @classmethod
    def of(cls, people: Sequence[Candidate]) -> Candidates:
        if not people:
            return cls((), np.zeros((0, 3)), np.zeros((0, 0, 3)), np.zeros(0, int))
        return cls(tuple(people), np.array([p.head for p in people]), np.array([p.joints for p in people]),
                   np.array([p.track_id for p in people]))


def _angles_deg(origin: np.ndarray, direction: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle between the ray and each point [...,3] seen from its origin, and the points' distance along the ray."""
    rel = points - origin
    dist = np.linalg.norm(rel, axis=-1)
    t = rel @ direction
    cos = t / np.maximum(dist, 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), t


def nearest_person(origin: np.ndarray, direction: np.ndarray, people: Candidates, conf: GazeConfig,
                   looker: int | None = None) -> GazeTarget | None:
    """Of the people other than track `looker`: the one whose head is nearest the ray in angle, within
    `head_tolerance_deg` (people look at faces, and the angle rather than the order along the ray picks the one
    looked at where several are near it); else the first along the ray one of whose joints is within
    `body_tolerance_deg`; None when nobody is."""
    others = np.flatnonzero(people.tracks != looker) if looker is not None else np.arange(len(people.people))
    if not len(others):
        return None
    head_angles, head_ts = _angles_deg(origin, direction, people.heads[others])
    k = int(np.argmin(head_angles))
    if head_angles[k] <= conf.head_tolerance_deg:
        person = people.people[others[k]]
        return _person_target(person, "head", float(head_ts[k]), person.head)
    angles, ts = _angles_deg(origin, direction, people.joints[others])  # [M,23]
    ts = np.where(angles <= conf.body_tolerance_deg, ts, np.inf)
    if not np.isfinite(ts).any():
        return None
    m, j = np.unravel_index(int(np.argmin(ts)), ts.shape)
    person = people.people[others[m]]
    return _person_target(person, "body", float(ts[m, j]), person.joints[j])


def _person_target(person: Candidate, part: str, distance: float, point: np.ndarray) -> GazeTarget:
    return GazeTarget(kind="person", track_id=person.track_id, part=part, distance=distance,
                      point=tuple(float(v) for v in point), seen_in=person.seen_in)


def set_hits(grid: DensityGrid, origins: np.ndarray, directions: np.ndarray, opacity: float) -> np.ndarray:
    """[N] distance along each ray where the set's opacity first reaches `opacity` (inf: never inside the grid)."""
    if not len(origins):
        return np.zeros(0)
    corners = grid.corners_world()
    reach = np.linalg.norm(corners[None] - origins[:, None], axis=-1).max(axis=1)  # beyond it the ray left the grid
    return ray_termination_depth(grid, origins, directions, reach, opacity)


def choose_target(origin: np.ndarray, direction: np.ndarray, people: Candidates, set_distance: float,
                  conf: GazeConfig, looker: int | None = None) -> GazeTarget:
    """The person (other than track `looker`) the ray passes near unless the set stands in front of them; else the
    set; else none."""
    person = nearest_person(origin, direction, people, conf, looker)
    if person is not None and (person.distance is None or person.distance <= set_distance):
        return person
    if np.isfinite(set_distance):
        point = origin + set_distance * direction
        return GazeTarget(kind="set", distance=float(set_distance), point=tuple(float(v) for v in point))
    return GazeTarget(kind="none")
