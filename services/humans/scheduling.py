"""In what order and batches the detections are fitted: multi-shot fits at the matched shot changes,
then monocular fits in rounds spreading out from the frames already fitted (each round batched by
whether the person-frames have a track shape, a neighbour's fit to start from, and a calibrated camera:
an uncalibrated frame is fitted in its own camera frame, without E_structure; a neighbour's fit of the other
kind is carried across through the calibrated frame's camera)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch

from services.humans.body.interface import BodyModel, BodyParams
from services.humans.cameras import Camera
from services.humans.config import HumansStageConfig
from services.humans.fit.config import MonocularConfig
from services.humans.fit.init import HIPS, is_seated, rigidly_moved, seat_clearance, sole_clearance
from services.humans.fit.monocular import fit_monocular
from services.humans.fit.structure import StructureTerm
from services.humans.fit.support import SupportSurfaces, cameras_up, floor_checked, from_people, with_seats
from services.humans.identity import ShotChangeFit, nearest_shape
from shared.contracts.keypoints import PersonKeypoints
from shared.stage_context import StageContext, raise_if_cancelled


@dataclasses.dataclass
class FittedDetection:
    """One fitted detection, before its track id is known."""

    params: BodyParams  # batch 1
    joints: np.ndarray  # [23,3] world
    height: float
    reproj_px: float
    cost: float
    method: str
    shape_from: str
    support_gap_m: float | None = None  # monocular, with support surfaces: lowest joint above its support
    flipped: bool = False  # fitted with the detection's left/right labels swapped


def multishot_fits(changes: list[ShotChangeFit]) -> dict[tuple[int, int], FittedDetection]:
    """The fit of each matched detection; a detection matched at two changes keeps the cheaper."""
    fits: dict[tuple[int, int], FittedDetection] = {}
    for ch in changes:
        for m in ch.matches:
            pair = ch.result.pair(m.i, m.j)
            for key, params, joints, px, flipped in (
                ((ch.frame_a, m.i), pair.params_a, pair.joints_a, pair.reproj_px[0], pair.flipped[0]),
                ((ch.frame_b, m.j), pair.params_b, pair.joints_b, pair.reproj_px[1], pair.flipped[1]),
            ):
                if key not in fits or m.cost < fits[key].cost:
                    fits[key] = FittedDetection(params, np.asarray(joints, float), pair.height_m, float(px), m.cost, "multishot",
                                                "shot_change", flipped=flipped)
    return fits


def _multishot_joints(fits: dict[tuple[int, int], FittedDetection]) -> np.ndarray | None:
    """[N, 23, 3] world joints of the people placed from several views (multi-shot fits); None: none."""
    placed = [f.joints for f in fits.values() if f.method == "multishot"]
    return np.stack(placed) if placed else None


def floor_from_fits(model: BodyModel, conf: MonocularConfig, cams: Sequence[Camera],
                    fits: dict[tuple[int, int], FittedDetection]) -> SupportSurfaces | None:
    """A floor under the feet of the multi-shot fits (`support.from_people`), gravity from the cameras, for a set
    whose grid and points give none."""
    placed = _multishot_joints(fits)
    if placed is None or not cams:
        return None
    up = cameras_up(cams, conf.support.level_floor)
    return from_people(placed, up, sole_clearance(model), conf.support)


def floor_checked_by_fits(model: BodyModel, conf: MonocularConfig, support: SupportSurfaces | None,
                          fits: dict[tuple[int, int], FittedDetection]) -> SupportSurfaces | None:
    """`support` with the floor under the multi-shot fits' feet (`support.from_people`, at least 2 of them) where the
    density grid's floor lies more than `support.grid_floor_check_m` from it; the raised tops stay as the grid's floor
    chose them (a fog slab's tops are no seats)."""
    check = conf.support.grid_floor_check_m
    placed = _multishot_joints(fits)
    if support is None or support.source != "density_grid" or check is None or placed is None:
        return support
    cfg = conf.support.model_copy(update={"people_floor_min": conf.support.people_floor_min or 2})
    return floor_checked(support, from_people(placed, support.up, sole_clearance(model), cfg), check)


def support_with_sitters(model: BodyModel, conf: MonocularConfig, support: SupportSurfaces | None,
                         fits: dict[tuple[int, int], FittedDetection]) -> SupportSurfaces | None:
    """`support` with a seat under the hips of each multi-shot fit that sits (`support.with_seats`), where the
    config asks for them."""
    joints = _multishot_joints(fits)
    if support is None or conf.sitter_seat_radius_m is None or not conf.seat or joints is None:
        return support
    sitting = joints[is_seated(joints, support.up)]
    return with_seats(support, sitting[:, list(HIPS)].mean(1), seat_clearance(model), conf.sitter_seat_radius_m)


@dataclasses.dataclass(frozen=True)
class MonocularTodo:
    frame: int
    detection: int
    shape: torch.Tensor | None  # the track's shape, None: free
    init: BodyParams | None = None  # a neighbouring frame's fit of the same person
    calibrated: bool = True  # False: the frame's own camera frame, no structure term


def monocular_todo(conf: HumansStageConfig, people: list[list[PersonKeypoints]], fitted: dict[tuple[int, int], FittedDetection],
                   person_of: dict[tuple[int, int], int], shapes: dict[int, list], times: np.ndarray, ctx: StageContext,
                   calibrated: Sequence[bool] | None = None) -> list[MonocularTodo]:
    """Every detection without a multi-shot fit, with its track's shape from the nearest shot change;
    `calibrated[k]`: whether frame k has a registered camera (all, when None)."""
    use_shape = conf.monocular.use_shape
    todo = [MonocularTodo(k, d, nearest_shape(shapes.get(person_of[(k, d)]), times[k]) if use_shape else None,
                          calibrated=True if calibrated is None else bool(calibrated[k]))
            for k in range(len(people)) for d in range(len(people[k])) if (k, d) not in fitted]
    if use_shape and any(it.shape is None for it in todo):
        free = sorted({person_of[(it.frame, it.detection)] for it in todo if it.shape is None})
        ctx.warn(f"{len(free)} people were never matched at a shot change: their shape is fitted per frame, "
                 f"so their scale in the set is less certain (ids {free[:10]})")
    return todo


def _one(params: BodyParams, n: int) -> BodyParams:
    return params.index([n])


def _fit_batch(model: BodyModel, conf: HumansStageConfig, items: list[MonocularTodo], people, cams, structure,
               support: SupportSurfaces | None) -> list[FittedDetection]:
    """One batched monocular fit of items that all have, or all lack, a shape, an init and a calibrated camera."""
    with_shape = items[0].shape is not None
    cfg = conf.monocular if with_shape else conf.monocular.model_copy(update={"use_shape": False})
    shapes = torch.stack([it.shape for it in items]) if with_shape else None
    cams_b = [cams[it.frame] for it in items]
    if not items[0].calibrated:  # the grid and the support surfaces are in the world, not in a frame's camera
        structure, support = None, None
    people_b = [people[it.frame][it.detection] for it in items]
    fits = [fit_monocular(model, cams_b, people_b, shapes, cfg, structure, support=support)]
    if items[0].init is not None:
        fits.append(fit_monocular(model, cams_b, people_b, shapes, cfg, structure, init=BodyParams.cat([it.init for it in items]),
                                  support=support))
    shape_from = "shot_change" if with_shape else "free"
    out = []
    for n in range(len(items)):
        f = min(fits, key=lambda fit: float(fit.energy[n]))
        gap = None if f.support_gap_m is None else float(f.support_gap_m[n])
        flipped = False if f.flipped is None else bool(f.flipped[n])
        out.append(FittedDetection(_one(f.params, n), f.joints[n], float(f.height_m[n]), float(f.reproj_px[n]), float(f.reproj_norm[n]),
                        "monocular", shape_from, gap, flipped))
    return out


Carry = Callable[[BodyParams, int, int], BodyParams]


def frame_carry(model: BodyModel, cams: Sequence[Camera], calibrated: Sequence[bool]) -> Carry:
    """A fit of frame `src` as an init for frame `dst` of the same shot: as it is between frames of one kind;
    between a calibrated frame (world) and an uncalibrated one (its own camera frame), through the calibrated
    frame's camera (a shot's camera moves little from one frame to the next)."""

    def carry(params: BodyParams, src: int, dst: int) -> BodyParams:
        if calibrated[src] == calibrated[dst]:
            return params
        cam = cams[src] if calibrated[src] else cams[dst]
        R, t = (cam.R, cam.t) if calibrated[src] else (cam.R.T, -cam.R.T @ cam.t)
        return rigidly_moved(model, params, R, t)

    return carry


def _ready(pending: dict[tuple[int, int], MonocularTodo], fitted: dict[tuple[int, int], FittedDetection], person_of: dict,
           segment_of: Sequence[int], conf: HumansStageConfig, carry: Carry | None = None) -> list[MonocularTodo]:
    """Pending detections with a fitted neighbour of the same person in the same shot (as their init, moved by
    `carry` into the detection's frame of reference); when there is none, the earliest pending detection of
    each person (fitted from scratch)."""
    where = {(k, person_of[(k, d)]): (k, d) for k, d in fitted}
    ready = []
    if conf.monocular_propagate:
        for (k, d), item in pending.items():
            for nk in (k - 1, k + 1):
                if 0 <= nk < len(segment_of) and segment_of[nk] == segment_of[k] and (nk, person_of[(k, d)]) in where:
                    init = fitted[where[(nk, person_of[(k, d)])]].params
                    ready.append(dataclasses.replace(item, init=init if carry is None else carry(init, nk, k)))
                    break
        if ready:
            return ready
    first: dict[int, MonocularTodo] = {}
    for (k, d) in sorted(pending):
        first.setdefault(person_of[(k, d)], pending[(k, d)])
    return list(first.values()) if conf.monocular_propagate else list(pending.values())


def monocular_rounds(model: BodyModel, conf: HumansStageConfig, todo: list[MonocularTodo], fitted: dict[tuple[int, int], FittedDetection],
               person_of: dict, segment_of: Sequence[int], people: list[list[PersonKeypoints]], cams: list[Camera],
               structure: StructureTerm | None, ctx: StageContext, calibrated: Sequence[bool] | None = None,
               support: SupportSurfaces | None = None) -> dict[tuple[int, int], FittedDetection]:
    """Monocular fits of `todo`, in rounds spreading out from the frames already `fitted`; `calibrated[k]`:
    whether frame k has a registered camera (all, when None), see `frame_carry`."""
    pending = {(it.frame, it.detection): it for it in todo}
    fitted = dict(fitted)
    out: dict[tuple[int, int], FittedDetection] = {}
    carry = None if calibrated is None or all(calibrated) else frame_carry(model, cams, calibrated)
    while pending:
        ready = _ready(pending, fitted, person_of, segment_of, conf, carry)
        groups: dict[tuple[bool, bool, bool], list[MonocularTodo]] = {}
        for it in sorted(ready, key=lambda it: (it.frame, it.detection)):
            groups.setdefault((it.shape is not None, it.init is not None, it.calibrated), []).append(it)
        for items in groups.values():
            for start in range(0, len(items), conf.monocular_batch):
                raise_if_cancelled(ctx)
                done = len(todo) - len(pending)
                ctx.progress(done / max(len(todo), 1), f"monocular fits {done}/{len(todo)}")
                chunk = items[start : start + conf.monocular_batch]
                for it, fit in zip(chunk, _fit_batch(model, conf, chunk, people, cams, structure, support)):
                    key = (it.frame, it.detection)
                    out[key] = fitted[key] = fit
                    del pending[key]
    return out
