"""The humans stage: 3D bodies of every person in every registered frame, with one identity per person.

`main(conf, inputs, outputs, ctx)` reads the episode's artifacts from the store view `outputs`
(`cameras.json`, `frames.json`, the frames, and `nerf/density_grid.npz` when the NeRF stage made one)
and, for precomputed detections only, the episode folder. Steps:

1. 2D keypoints of every person in every registered frame (detected, or OpenPose / COCO files):
   `humans/keypoints.json`.
2. Frames in time order (`time_s` when every frame has one, else the cameras.json order); a shot
   segment is a run of consecutive frames with the same shot id; a shot change is the last frame of
   one segment and the first of the next.
3. Within each segment, detections are tracked frame to frame (`reid.track_shot`).
4. At each shot change, every candidate pair is fitted by calibrated multi-shot fitting and matched
   by the Hungarian algorithm with a no-match threshold (`humans/reid.json`); matches merge the
   segments' tracks into one id per person (`reid.assign_identities`). Matched detections keep their
   multi-shot fit; the pair's shape is the person's shape estimate there.
5. Every other detection gets a contextual monocular fit: the frame's camera, the shape of its track
   from the nearest shot change where the track was matched (free shape when there is none), and
   E_structure from the density grid when there is one.
6. `humans/people.json` (tracks, heights), the sitcoms3D-release exports, GLB (or OBJ) meshes on request,
   `humans/report.json`, and `humans/humans.json` last (its presence means the stage finished).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel

from services.humans import exports, reid, skeleton
from services.humans.body_model import AnnyBody, AnnyConfig, BodyModel, BodyParams, SmplBody, SmplConfig
from services.humans.cameras import Camera
from services.humans.config import HumansStageConfig
from services.humans.keypoint_sources import KeypointDetector, SourceFrame, decode_rgb, precomputed_keypoints
from services.humans.keypoints_io import KeypointFrame, KeypointsFile, PersonKeypoints
from services.humans.monocular import fit_monocular
from services.humans.multishot import MultiShotResult, fit_shot_change
from services.humans.structure import StructureTerm
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.humans import (
    BodyParameters,
    FrameHumans,
    HumansFile,
    PeopleFile,
    Person,
    PersonFit,
    ReidFile,
    ReidMatch,
    ShotChange,
)
from shared.errors import InputError, MissingArtifact
from shared.geometry.density_grid import DensityGrid
from shared.stage_context import ScaledContext, StageContext, raise_if_cancelled
from shared.store.base import ObjectStore

MAX_DETAILED_WARNINGS = 20


class HumansInputs(BaseModel):
    episode_dir: Path | None = None  # read only for precomputed detections


class HumansSummary(BaseModel):
    frames: int  # registered frames
    detections: int
    detections_skipped: int
    shot_changes: int
    matches: int
    people: int
    multishot_fits: int
    monocular_fits: int
    unfitted: int
    structure_term: bool
    keypoint_source: str
    timings_s: dict[str, float] = {}
    artifacts: list[str] = []


@dataclasses.dataclass
class _Fit:
    """One fitted detection, before its track id is known."""

    params: BodyParams  # batch 1
    joints: np.ndarray  # [23,3] world
    height: float
    reproj_px: float
    cost: float
    method: str
    shape_from: str


@dataclasses.dataclass
class _Change:
    segment: int  # the change is between segment and segment + 1
    frame_a: int
    frame_b: int
    result: MultiShotResult
    matches: list[reid.Match]


# ----------------------------------------------------------------------------- episode order
def episode_frames(cameras: CamerasFile) -> list[CameraFrame]:
    """Registered frames in time order (`time_s` when every frame has one, else file order)."""
    registered = cameras.registered()
    if registered and all(f.time_s is not None for f in registered):
        return sorted(registered, key=lambda f: f.time_s)
    return registered


def shot_segments(frames: Sequence[CameraFrame]) -> list[list[int]]:
    """Runs of consecutive frames with the same shot id (indices into `frames`)."""
    segments: list[list[int]] = []
    for k, frame in enumerate(frames):
        if segments and frames[segments[-1][-1]].shot == frame.shot:
            segments[-1].append(k)
        else:
            segments.append([k])
    return segments


def _frame_times(frames: Sequence[CameraFrame]) -> np.ndarray:
    if frames and all(f.time_s is not None for f in frames):
        return np.array([f.time_s for f in frames], dtype=float)
    return np.arange(len(frames), dtype=float)


# ----------------------------------------------------------------------------- inputs
def _load_cameras(outputs: ObjectStore) -> CamerasFile:
    if not outputs.exists(keys.CAMERAS):
        raise MissingArtifact("the humans stage needs cameras.json: run the sfm stage first (or supply cameras)")
    return outputs.get_model(keys.CAMERAS, CamerasFile)


def _source_frames(frames: Sequence[CameraFrame], index: FrameIndex | None) -> list[SourceFrame]:
    records = {} if index is None else {r.image_name: r for r in index.frames}
    out = []
    for f in frames:
        rec = records.get(f.image_name)
        is_image = rec is not None and rec.source == rec.image_name
        out.append(SourceFrame(image_name=f.image_name, width=f.width, height=f.height,
                               source=rec.source if rec else None, is_image=is_image))
    return out


def _structure(conf: HumansStageConfig, outputs: ObjectStore, ctx: StageContext, tmp: Path) -> StructureTerm | None:
    if not conf.monocular.use_structure:
        return None
    if not outputs.exists(conf.density_grid_key):
        ctx.warn(f"no density grid ({conf.density_grid_key}): bodies are fitted without the structure term "
                 "(E_structure off); run the nerf stage first to keep bodies out of the set's geometry")
        return None
    path = outputs.get_file(conf.density_grid_key, tmp / "density_grid.npz")
    try:
        grid = DensityGrid.load(path)
    except InputError as exc:
        ctx.warn(f"the density grid could not be used ({exc.message}): structure term off")
        return None
    return StructureTerm(grid, conf.structure)


def _keypoints(conf: HumansStageConfig, inputs: HumansInputs, outputs: ObjectStore, frames: Sequence[CameraFrame],
               index: FrameIndex | None, ctx: StageContext) -> tuple[dict[str, KeypointFrame], dict[str, float]]:
    n = len(frames)

    def check(k: int, name: str) -> None:
        raise_if_cancelled(ctx)
        ctx.progress(k / max(n, 1), f"keypoints of {name}")

    if conf.keypoints != "detect":
        t0 = time.perf_counter()
        found = precomputed_keypoints(conf, inputs.episode_dir, _source_frames(frames, index), ctx.warn, check)
        return found, {"keypoints_s": time.perf_counter() - t0}
    out: dict[str, KeypointFrame] = {}
    with KeypointDetector(conf) as detector:
        for k, frame in enumerate(frames):
            check(k, frame.image_name)
            key = keys.FRAMES_PREFIX + frame.image_name
            if not outputs.exists(key):
                ctx.warn(f"frame {frame.image_name} is not in the store: no people there")
                out[frame.image_name] = KeypointFrame(image=frame.image_name)
                continue
            try:
                rgb = decode_rgb(outputs.get_bytes(key), frame.image_name)
            except InputError as exc:
                ctx.warn(f"{exc.message}: no people there")
                out[frame.image_name] = KeypointFrame(image=frame.image_name)
                continue
            out[frame.image_name] = detector.detect(rgb, frame.image_name)
        t = detector.timing
        return out, {"keypoints_s": t.boxes_s + t.pose_s, "keypoints_per_frame_s": t.per_frame_s,
                     "person_boxes_s": t.boxes_s, "blazepose_s": t.pose_s}


def _warn_skipped(frames: Sequence[KeypointFrame], ctx: StageContext) -> int:
    with_skips = [f for f in frames if f.skipped]
    for f in with_skips[:MAX_DETAILED_WARNINGS]:
        reasons = "; ".join(f"#{s.index}: {s.reason}" for s in f.skipped)
        ctx.warn(f"frame {f.image}: {len(f.skipped)} detection(s) skipped ({reasons})")
    if len(with_skips) > MAX_DETAILED_WARNINGS:
        rest = sum(len(f.skipped) for f in with_skips[MAX_DETAILED_WARNINGS:])
        ctx.warn(f"{rest} more detections skipped in {len(with_skips) - MAX_DETAILED_WARNINGS} more frames")
    return sum(len(f.skipped) for f in frames)


# ----------------------------------------------------------------------------- fitting
def _one(params: BodyParams, n: int) -> BodyParams:
    return params.index([n])


def _track_within_segments(segments: list[list[int]], people: list[list[PersonKeypoints]], conf: HumansStageConfig
                           ) -> dict[tuple[int, int], tuple[int, int]]:
    """(frame, detection) -> (segment, track within the segment)."""
    local: dict[tuple[int, int], tuple[int, int]] = {}
    for s, seg in enumerate(segments):
        ids = reid.track_shot([people[k] for k in seg], conf.tracker)
        for k, frame_ids in zip(seg, ids):
            for d, t in enumerate(frame_ids):
                local[(k, d)] = (s, t)
    return local


def _shot_changes(model: BodyModel, conf: HumansStageConfig, segments: list[list[int]], people: list[list[PersonKeypoints]],
                  cams: list[Camera], ctx: StageContext) -> list[_Change]:
    changes = []
    total = max(len(segments) - 1, 1)
    for s in range(len(segments) - 1):
        raise_if_cancelled(ctx)
        ka, kb = segments[s][-1], segments[s + 1][0]
        ctx.progress(s / total, f"shot change {s + 1}/{total}: {len(people[ka])} x {len(people[kb])} candidate pairs")
        res = fit_shot_change(model, cams[ka], people[ka], cams[kb], people[kb], conf.multishot)
        changes.append(_Change(s, ka, kb, res, reid.match(res.cost, conf.no_match_threshold)))
    return changes


def _multishot_fits(changes: list[_Change]) -> dict[tuple[int, int], _Fit]:
    """The fit of each matched detection; a detection matched at two changes keeps the cheaper."""
    fits: dict[tuple[int, int], _Fit] = {}
    for ch in changes:
        for m in ch.matches:
            pair = ch.result.pair(m.i, m.j)
            for key, params, joints, px in (
                ((ch.frame_a, m.i), pair.params_a, pair.joints_a, pair.reproj_px[0]),
                ((ch.frame_b, m.j), pair.params_b, pair.joints_b, pair.reproj_px[1]),
            ):
                if key not in fits or m.cost < fits[key].cost:
                    fits[key] = _Fit(params, np.asarray(joints, float), pair.height_m, float(px), m.cost, "multishot", "shot_change")
    return fits


def _track_shapes(changes: list[_Change], local: dict, identity: dict, times: np.ndarray) -> dict[int, list[tuple[float, torch.Tensor, float]]]:
    """Per person id: (time of the shot change, shape [S], height) of every change where it was matched."""
    shapes: dict[int, list[tuple[float, torch.Tensor, float]]] = {}
    for ch in changes:
        t = 0.5 * (times[ch.frame_a] + times[ch.frame_b])
        for m in ch.matches:
            pair = ch.result.pair(m.i, m.j)
            pid = identity[local[(ch.frame_a, m.i)]]
            shapes.setdefault(pid, []).append((t, pair.params_a.shape[0].clone(), pair.height_m))
    return shapes


def _nearest_shape(entries: list[tuple[float, torch.Tensor, float]] | None, t: float) -> torch.Tensor | None:
    if not entries:
        return None
    return min(entries, key=lambda e: abs(e[0] - t))[1]


@dataclasses.dataclass(frozen=True)
class _Todo:
    frame: int
    detection: int
    shape: torch.Tensor | None  # the track's shape, None: free
    init: BodyParams | None = None  # a neighbouring frame's fit of the same person


def _fit_batch(model: BodyModel, conf: HumansStageConfig, items: list[_Todo], people, cams, structure) -> list[_Fit]:
    """One batched monocular fit of items that all have, or all lack, a shape and an init."""
    with_shape = items[0].shape is not None
    cfg = conf.monocular if with_shape else conf.monocular.model_copy(update={"use_shape": False})
    shapes = torch.stack([it.shape for it in items]) if with_shape else None
    cams_b = [cams[it.frame] for it in items]
    people_b = [people[it.frame][it.detection] for it in items]
    fits = [fit_monocular(model, cams_b, people_b, shapes, cfg, structure)]
    if items[0].init is not None:
        fits.append(fit_monocular(model, cams_b, people_b, shapes, cfg, structure, init=BodyParams.cat([it.init for it in items])))
    shape_from = "shot_change" if with_shape else "free"
    out = []
    for n in range(len(items)):
        f = min(fits, key=lambda fit: float(fit.energy[n]))
        out.append(_Fit(_one(f.params, n), f.joints[n], float(f.height_m[n]), float(f.reproj_px[n]), float(f.reproj_norm[n]),
                        "monocular", shape_from))
    return out


def _ready(pending: dict[tuple[int, int], _Todo], fitted: dict[tuple[int, int], _Fit], person_of: dict,
           segment_of: list[int], conf: HumansStageConfig) -> list[_Todo]:
    """Pending detections with a fitted neighbour of the same person in the same shot (as their init);
    when there is none, the earliest pending detection of each person (fitted from scratch)."""
    where = {(k, person_of[(k, d)]): (k, d) for k, d in fitted}
    ready = []
    if conf.monocular_propagate:
        for (k, d), item in pending.items():
            for nk in (k - 1, k + 1):
                if 0 <= nk < len(segment_of) and segment_of[nk] == segment_of[k] and (nk, person_of[(k, d)]) in where:
                    ready.append(dataclasses.replace(item, init=fitted[where[(nk, person_of[(k, d)])]].params))
                    break
        if ready:
            return ready
    first: dict[int, _Todo] = {}
    for (k, d) in sorted(pending):
        first.setdefault(person_of[(k, d)], pending[(k, d)])
    return list(first.values()) if conf.monocular_propagate else list(pending.values())


def _monocular(model: BodyModel, conf: HumansStageConfig, todo: list[_Todo], fitted: dict[tuple[int, int], _Fit],
               person_of: dict, segment_of: list[int], people: list[list[PersonKeypoints]], cams: list[Camera],
               structure: StructureTerm | None, ctx: StageContext) -> dict[tuple[int, int], _Fit]:
    """Monocular fits of `todo`, in rounds spreading out from the frames already `fitted`."""
    pending = {(it.frame, it.detection): it for it in todo}
    fitted = dict(fitted)
    out: dict[tuple[int, int], _Fit] = {}
    while pending:
        ready = _ready(pending, fitted, person_of, segment_of, conf)
        groups: dict[tuple[bool, bool], list[_Todo]] = {}
        for it in sorted(ready, key=lambda it: (it.frame, it.detection)):
            groups.setdefault((it.shape is not None, it.init is not None), []).append(it)
        for items in groups.values():
            for start in range(0, len(items), conf.monocular_batch):
                raise_if_cancelled(ctx)
                done = len(todo) - len(pending)
                ctx.progress(done / max(len(todo), 1), f"monocular fits {done}/{len(todo)}")
                chunk = items[start : start + conf.monocular_batch]
                for it, fit in zip(chunk, _fit_batch(model, conf, chunk, people, cams, structure)):
                    key = (it.frame, it.detection)
                    out[key] = fitted[key] = fit
                    del pending[key]
    return out


def _person_fit(fit: _Fit, track_id: int, detection: int, person: PersonKeypoints, cam: Camera) -> PersonFit | None:
    p = fit.params
    values = [fit.joints, p.pose.numpy(), p.orient.numpy(), p.transl.numpy(), p.shape.numpy()]
    if not all(np.all(np.isfinite(v)) for v in values) or not np.isfinite(fit.reproj_px) or not fit.height > 0:
        return None
    return PersonFit(
        track_id=track_id, detection=detection, box=person.box,
        keypoints=np.concatenate([person.xy(), person.conf()[:, None]], 1).round(3).tolist(),
        params=BodyParameters(orient=p.orient[0].tolist(), transl=p.transl[0].tolist(), pose=p.pose[0].tolist(),
                              shape=p.shape[0].tolist()),
        joints_world=fit.joints.round(5).tolist(), joints_camera=cam.to_camera(fit.joints).round(5).tolist(),
        height_m=fit.height, reprojection_error_px=max(fit.reproj_px, 0.0), cost=max(fit.cost, 0.0),
        method=fit.method, shape_from=fit.shape_from,
    )


# ----------------------------------------------------------------------------- documents
def _reid_file(conf: HumansStageConfig, changes: list[_Change], frames: list[CameraFrame], local: dict, identity: dict) -> ReidFile:
    out = []
    for ch in changes:
        cost = [[float(c) if np.isfinite(c) else None for c in row] for row in ch.result.cost]
        matches = [ReidMatch(detection_a=m.i, detection_b=m.j, cost=m.cost, track_id=identity[local[(ch.frame_a, m.i)]])
                   for m in ch.matches]
        M, N = ch.result.cost.shape
        fa, fb = frames[ch.frame_a], frames[ch.frame_b]
        out.append(ShotChange(
            frame_a=fa.image_name, frame_b=fb.image_name, shot_a=fa.shot, shot_b=fb.shot, cost=cost, matches=matches,
            unmatched_a=sorted(set(range(M)) - {m.i for m in ch.matches}),
            unmatched_b=sorted(set(range(N)) - {m.j for m in ch.matches}), seconds=ch.result.seconds,
        ))
    return ReidFile(mode=conf.multishot.mode, threshold=conf.no_match_threshold, shot_changes=out)


def _people_file(frames_out: list[FrameHumans], shapes: dict[int, list]) -> PeopleFile:
    seen: dict[int, list[tuple[FrameHumans, PersonFit]]] = {}
    for fh in frames_out:
        for p in fh.people:
            seen.setdefault(p.track_id, []).append((fh, p))
    people = []
    for tid in sorted(seen):
        items = seen[tid]
        entries = shapes.get(tid, [])
        if entries:
            height, source = float(np.median([e[2] for e in entries])), "shot_change"
            shape = torch.stack([e[1] for e in entries]).median(0).values.tolist()
        else:
            height, source = float(np.median([p.height_m for _, p in items])), "monocular"
            shape = None
        shots: list[str | None] = []
        for fh, _ in items:
            if fh.shot not in shots:
                shots.append(fh.shot)
        people.append(Person(track_id=tid, frames=len(items), first_frame=items[0][0].image_name,
                             last_frame=items[-1][0].image_name, shots=shots, height_m=height, height_source=source,
                             shape=shape, shot_changes_matched=len(entries)))
    return PeopleFile(people=people)


def build_body_model(conf: HumansStageConfig) -> BodyModel:
    """The body model the config selects; InputError when SMPL is chosen without usable model files."""
    if conf.body_model == "smpl":
        if conf.smpl_model_path is None:
            raise InputError('body_model "smpl" needs smpl_model_path: the SMPL model files you are licensed to use '
                             "(smpl.is.tue.mpg.de); the default body model \"anny\" needs none")
        return SmplBody(conf.smpl_model_path, SmplConfig(gender=conf.smpl_gender))
    return AnnyBody(AnnyConfig(cache_dir=conf.anny_cache_dir))


def _write_meshes(model: BodyModel, conf: HumansStageConfig, outputs: ObjectStore, frames_out: list[FrameHumans],
                  ctx: StageContext) -> list[str]:
    written = []
    faces = model.faces
    encode = exports.glb_bytes if conf.mesh_format == "glb" else exports.obj_bytes
    for k, fh in enumerate(frames_out):
        raise_if_cancelled(ctx)
        if not fh.people:
            continue
        ctx.progress(k / len(frames_out), f"meshes of {fh.image_name}")
        verts = exports.mesh_vertices(model, fh.people)
        for fit, v in zip(fh.people, verts):
            name = f"person_{fit.track_id:03d}_det{fit.detection}"
            key = f"{keys.HUMANS_MESHES_PREFIX}{fh.image_name}/{name}.{conf.mesh_format}"
            outputs.put_bytes(key, encode(v, faces))
            written.append(key)
    return written


# ----------------------------------------------------------------------------- the stage
def main(conf: HumansStageConfig, inputs: HumansInputs, outputs: ObjectStore, ctx: StageContext,
         body: BodyModel | None = None) -> HumansSummary:
    """Run the stage (module docstring). `body`: a body model already built (tests, benchmarks)."""
    previous = torch.get_num_threads()
    if conf.torch_threads is not None:
        torch.set_num_threads(conf.torch_threads)
    try:
        with tempfile.TemporaryDirectory(prefix="sitcoms3d-humans-") as tmp:
            return _run(conf, inputs, outputs, ctx, body, Path(tmp))
    finally:
        torch.set_num_threads(previous)


def _run(conf: HumansStageConfig, inputs: HumansInputs, outputs: ObjectStore, ctx: StageContext,
         body: BodyModel | None, tmp: Path) -> HumansSummary:
    timings: dict[str, float] = {}
    # The body model first: a wrong SMPL path fails before the keypoints are detected.
    ctx.progress(0.0, "loading the body model")
    t0 = time.perf_counter()
    model = body if body is not None else build_body_model(conf)
    timings["body_model_s"] = time.perf_counter() - t0
    cameras = _load_cameras(outputs)
    frames = episode_frames(cameras)
    if not frames:
        raise MissingArtifact("cameras.json has no registered frame: there is nothing to place people in")
    cams = [Camera.from_frame(f) for f in frames]
    index = outputs.get_model(keys.FRAMES_INDEX, FrameIndex) if outputs.exists(keys.FRAMES_INDEX) else None
    structure = _structure(conf, outputs, ctx, tmp)

    found, t_kp = _keypoints(conf, inputs, outputs, frames, index, ScaledContext(ctx, 0.0, 0.3))
    timings.update(t_kp)
    kp_frames = [found[f.image_name] for f in frames]
    skipped = _warn_skipped(kp_frames, ctx)
    outputs.put_json(keys.HUMANS_KEYPOINTS, KeypointsFile(source=conf.keypoints, frames=kp_frames))
    people = [f.people for f in kp_frames]

    raise_if_cancelled(ctx)

    segments = shot_segments(frames)
    times = _frame_times(frames)
    local = _track_within_segments(segments, people, conf)
    t0 = time.perf_counter()
    changes = _shot_changes(model, conf, segments, people, cams, ScaledContext(ctx, 0.32, 0.55))
    timings["multishot_s"] = time.perf_counter() - t0
    n_pairs = sum(r.result.cost.size for r in changes)
    if n_pairs:
        timings["multishot_per_pair_s"] = timings["multishot_s"] / n_pairs
    links = [reid.ShotChangeLink(str(ch.segment), str(ch.segment + 1),
                                 tuple((local[(ch.frame_a, m.i)][1], local[(ch.frame_b, m.j)][1]) for m in ch.matches))
             for ch in changes]
    shot_tracks: dict[str, set[int]] = {}
    for s, t in local.values():
        shot_tracks.setdefault(str(s), set()).add(t)
    merged = reid.assign_identities(shot_tracks, links)
    identity = {(s, t): merged[(str(s), t)] for s, t in local.values()}

    fits = _multishot_fits(changes)
    shapes = _track_shapes(changes, local, identity, times)
    use_shape = conf.monocular.use_shape
    person_of = {kd: identity[st] for kd, st in local.items()}
    todo = [_Todo(k, d, _nearest_shape(shapes.get(person_of[(k, d)]), times[k]) if use_shape else None)
            for k in range(len(frames)) for d in range(len(people[k])) if (k, d) not in fits]
    if use_shape and any(it.shape is None for it in todo):
        free = sorted({person_of[(it.frame, it.detection)] for it in todo if it.shape is None})
        ctx.warn(f"{len(free)} people were never matched at a shot change: their shape is fitted per frame, "
                 f"so their scale in the set is less certain (ids {free[:10]})")
    t0 = time.perf_counter()
    segment_of = [s for s, seg in enumerate(segments) for _ in seg]
    fits.update(_monocular(model, conf, todo, fits, person_of, segment_of, people, cams, structure,
                           ScaledContext(ctx, 0.55, 0.92)))
    timings["monocular_s"] = time.perf_counter() - t0
    if todo:
        timings["monocular_per_person_frame_s"] = timings["monocular_s"] / len(todo)

    raise_if_cancelled(ctx)
    ctx.progress(0.92, "writing the people")
    frames_out: list[FrameHumans] = []
    unfitted = 0
    for k, frame in enumerate(frames):
        fh = FrameHumans(image_name=frame.image_name, shot=frame.shot, time_s=frame.time_s,
                         skipped=[f"#{s.index}: {s.reason}" for s in kp_frames[k].skipped])
        for d, person in enumerate(people[k]):
            pf = _person_fit(fits[(k, d)], identity[local[(k, d)]], d, person, cams[k])
            if pf is None:
                unfitted += 1
                fh.skipped.append(f"detection {d}: the fit did not converge to finite values")
                ctx.warn(f"frame {frame.image_name}: detection {d} could not be fitted")
                continue
            fh.people.append(pf)
        frames_out.append(fh)

    reid_doc = _reid_file(conf, changes, frames, local, identity)
    people_doc = _people_file(frames_out, shapes)
    humans_doc = HumansFile(
        body_model=type(model).__name__, joint_names=list(skeleton.JOINT_NAMES), pose_bones=list(model.pose_names),
        shape_names=list(model.shape_names), structure_term=structure is not None, frames=frames_out,
    )
    cam_by_name = {f.image_name: c for f, c in zip(frames, cams)}
    outputs.put_json(keys.HUMANS_REID, reid_doc)
    outputs.put_json(keys.HUMANS_PEOPLE, people_doc)
    outputs.put_json(keys.EXPORT_HUMAN_DATA, exports.human_data(frames_out, found, cam_by_name, model))
    outputs.put_json(keys.EXPORT_HUMAN_PAIRS, exports.human_pairs(reid_doc))
    written = [keys.HUMANS_KEYPOINTS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.EXPORT_HUMAN_DATA, keys.EXPORT_HUMAN_PAIRS]
    if conf.export_meshes:
        written += _write_meshes(model, conf, outputs, frames_out, ScaledContext(ctx, 0.93, 0.99))

    multishot_fits = sum(p.method == "multishot" for f in frames_out for p in f.people)
    summary = HumansSummary(
        frames=len(frames), detections=sum(len(p) for p in people), detections_skipped=skipped,
        shot_changes=len(changes), matches=sum(len(c.matches) for c in changes), people=len(people_doc.people),
        multishot_fits=multishot_fits, monocular_fits=sum(len(f.people) for f in frames_out) - multishot_fits,
        unfitted=unfitted, structure_term=structure is not None, keypoint_source=conf.keypoints,
        timings_s={k: round(v, 4) for k, v in timings.items()},
    )
    outputs.put_json(keys.HUMANS_REPORT, summary)
    outputs.put_json(keys.HUMANS, humans_doc)
    summary.artifacts = sorted(written + [keys.HUMANS_REPORT, keys.HUMANS])
    return summary
