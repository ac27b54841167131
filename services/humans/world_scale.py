"""The metric scale of the camera world: how many metres one unit of cameras.json is.

SfM cameras live in a world of arbitrary unit, while the body model, its height prior and every fitting
tolerance are in metres. At each shot change between registered frames, the pairs of detections that
triangulate consistently (`reid.triangulation_cost`, matched one to one under `max_pair_cost`) are one person
seen twice: triangulated, their limb lengths are in world units; the same limbs of the body of the prior's mean
height are in metres. Their ratio (median over the limbs) is one measurement. The measurements are grouped by
person (the within-shot tracks chained through those pairs), and the estimate is the median over the people of
each one's median: every actor counts once, however many shot changes they are seen at, so the world is scaled
to make the cast's typical height the prior's mean (a sitcom's few actors each differ from it by up to 15 %). Supplied cameras are taken as metric; where nothing is seen from two views
the world is assumed metric (1.0), and the document says which (`WorldScale.source`).

The fits then run in the metric world (the cameras' centres, the density grid and the SfM points scaled by
`metres_per_unit`) and are written back in the world's unit (documents.py).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from services.humans import reid, skeleton
from services.humans.body.interface import BodyModel
from services.humans.cameras import Camera, triangulate_dlt
from services.humans.config import WorldScaleConfig
from services.humans.identity import Local, ShotChangeMatches, person_ids
from shared.contracts import artifacts as keys
from shared.contracts.humans import WorldScale
from shared.contracts.keypoints import PersonKeypoints
from shared.contracts.sfm import SfmSummary
from shared.geometry.density_grid import DensityGrid
from shared.stage_context import StageContext
from shared.store.base import ObjectStore

# Limbs and torso sides (skeleton.BONES without the face and feet, short and noisy in 2D): their lengths give a
# body's size whatever its pose (a similarity onto the standing body shrinks a seated one by ~20 %).
SIZE_BONES: tuple[tuple[int, int], ...] = skeleton.BONES[:12]


def limb_scale(points: np.ndarray, reference: np.ndarray, min_bones: int = 4) -> tuple[float, int, float] | None:
    """(median ratio of the SIZE_BONES lengths of `points` [23,3] to those of `reference` [23,3], bones used,
    their relative spread: MAD / median); NaN joints are unknown; None with fewer than `min_bones` bones known."""
    ratios = []
    for i, j in SIZE_BONES:
        ref = float(np.linalg.norm(reference[i] - reference[j]))
        got = float(np.linalg.norm(points[i] - points[j]))
        if np.isfinite(got) and got > 0 and ref > 0:
            ratios.append(got / ref)
    if len(ratios) < min_bones:
        return None
    median = float(np.median(ratios))
    return median, len(ratios), float(np.median(np.abs(np.array(ratios) / median - 1)))


@dataclasses.dataclass(frozen=True)
class ScaleSample:
    """One person triangulated at one shot change: metres per world unit, from `bones` limb lengths."""

    segment: int  # the change is between segment and segment + 1
    frame_a: int
    frame_b: int
    detection_a: int
    detection_b: int
    metres_per_unit: float
    bones: int


def reference_joints(model: BodyModel, height_m: float) -> np.ndarray:
    """The rest joints [23,3] (metres) of the body of the given height."""
    with torch.no_grad():
        return model.canonical_joints(model.shape_for_height(torch.tensor([height_m])))[0].double().numpy()


def pair_scale(cam_a: Camera, a: PersonKeypoints, cam_b: Camera, b: PersonKeypoints, reference: np.ndarray,
               conf: WorldScaleConfig) -> tuple[float, int] | None:
    """(metres per world unit, bones used) of one person seen in two calibrated views: the reference body's limb
    lengths (metres) against the triangulated ones (limb_scale); None with fewer than `min_bones` limbs
    triangulated in front of both cameras, or limbs that disagree by more than `max_limb_spread` (two different
    people triangulate into no body: 48 % on a wrong pair of the pipeline test, 5 % on true pairs of BlazePose)."""
    P = np.broadcast_to(np.stack([cam_a.P, cam_b.P]), (skeleton.NUM_JOINTS, 2, 3, 4))
    pts = triangulate_dlt(P, np.stack([a.xy(), b.xy()], 1), np.stack([a.conf(), b.conf()], 1).clip(0, None))
    safe = np.nan_to_num(pts)
    ok = (a.conf() > 0) & (b.conf() > 0) & (cam_a.to_camera(safe)[:, 2] > 0) & (cam_b.to_camera(safe)[:, 2] > 0)
    found = limb_scale(np.where(ok[:, None], pts, np.nan), reference, conf.min_bones)
    if found is None or found[2] > conf.max_limb_spread:
        return None
    return 1.0 / found[0], found[1]


def shot_change_samples(model: BodyModel, conf: WorldScaleConfig, height_m: float, segments: list[list[int]],
                        people: list[list[PersonKeypoints]], cams: Sequence[Camera], calibrated: Sequence[bool]
                        ) -> list[ScaleSample]:
    """One sample per person seen on both sides of a shot change between registered frames (see module)."""
    reference = reference_joints(model, height_m)
    out = []
    for s in range(len(segments) - 1):
        ka, kb = segments[s][-1], segments[s + 1][0]
        if not (calibrated[ka] and calibrated[kb]) or not people[ka] or not people[kb]:
            continue
        cost = reid.triangulation_cost(cams[ka], people[ka], cams[kb], people[kb], min_common=conf.min_bones)
        for m in reid.match(cost, conf.max_pair_cost):
            found = pair_scale(cams[ka], people[ka][m.i], cams[kb], people[kb][m.j], reference, conf)
            if found is not None:
                out.append(ScaleSample(s, ka, kb, m.i, m.j, *found))
    return out


def from_samples(samples: Sequence[ScaleSample], local: Local) -> WorldScale | None:
    """The median over the people of each person's median sample (people: the within-shot tracks `local` chained
    through the samples' pairs), with the people's relative spread (MAD / median); None without samples."""
    if not samples:
        return None
    changes = [ShotChangeMatches(s.segment, s.frame_a, s.frame_b, [reid.Match(s.detection_a, s.detection_b, 0.0)])
               for s in samples]
    person = person_ids(changes, local)
    by_person: dict[int, list[float]] = {}
    for s in samples:
        by_person.setdefault(person[local[(s.frame_a, s.detection_a)]], []).append(s.metres_per_unit)
    values = np.array([np.median(v) for v in by_person.values()])
    median = float(np.median(values))
    return WorldScale(metres_per_unit=median, source="shot_changes", samples=len(samples), people=len(values),
                      spread=float(np.median(np.abs(values - median)) / median))


def cameras_reconstructed(store: ObjectStore) -> bool:
    """Whether cameras.json came from the SfM stage's own reconstruction (its report says so), not from
    cameras the user supplied (known_cameras.json, or a cameras.json put in the store as it is)."""
    if not store.exists(keys.SFM_REPORT):
        return False
    return not store.get_model(keys.SFM_REPORT, SfmSummary).used_known_cameras


def metric_cameras(cams: Sequence[Camera], metres_per_unit: float) -> list[Camera]:
    """The same cameras in the metric world (x_metric = metres_per_unit * x_world): centres scaled."""
    return [c.with_world(c.R, c.t * metres_per_unit) for c in cams]


def metric_grid(grid: DensityGrid, metres_per_unit: float) -> DensityGrid:
    """The density grid in the metric world: its voxels scaled, its density (per unit length) divided, so a ray's
    opacity is unchanged."""
    s = float(metres_per_unit)
    to_metric = np.diag([s, s, s, 1.0])
    return DensityGrid(grid.sigma / s, grid.world_to_grid @ np.linalg.inv(to_metric), to_metric @ grid.grid_to_world,
                       grid.quality)


def measure(model: BodyModel, conf: WorldScaleConfig, height_m: float, store: ObjectStore, segments: list[list[int]],
            people: list[list[PersonKeypoints]], local: Local, cams: Sequence[Camera], calibrated: Sequence[bool],
            ctx: StageContext) -> WorldScale:
    """The world's scale as the config asks (see module): measured, supplied metric, or assumed (warned);
    `local`: the within-shot tracks (identity.track_within_segments)."""
    if conf.source == "metric" or (conf.source == "auto" and not cameras_reconstructed(store)):
        return WorldScale(metres_per_unit=1.0, source="supplied_metric")
    found = from_samples(shot_change_samples(model, conf, height_m, segments, people, cams, calibrated), local)
    if found is None:
        ctx.warn("no person was seen by two registered cameras at a shot change: the world's scale is unknown, "
                 "taken as 1 metre per unit (heights and monocular depths are uncertain; no ground contact)")
        return WorldScale(metres_per_unit=1.0, source="assumed")
    return found
