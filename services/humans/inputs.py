"""What the humans stage reads: every frame of cameras.json in time order (registered or not), the density grid
(E_structure), the support surfaces (from the density grid, else the SfM points) and the 2D keypoints of every frame
(detected on the stored frames, or precomputed in the episode folder), with lens distortion removed where the frame's
camera has one."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from services.humans.cameras import Camera
from services.humans.config import HumansStageConfig
from services.humans.fit import support as supports
from services.humans.fit.structure import StructureTerm
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.gaps import fill_track_gaps, refind
from services.humans.keypoints.laterality import LateralityTrack
from services.humans.keypoints.sources import (
    DetectionTiming,
    KeypointDetector,
    SourceFrame,
    decode_rgb,
    precomputed_keypoints,
)
from services.humans.world_scale import metric_grid
from services.persons.face import FaceCheck
from services.persons.recovery import FreshOnFailure, ModelFailure
from services.sfm.ply import read_ply_points
from shared.concurrency import ModelPool, usable_cores
from shared.contracts import artifacts as keys
from shared.contracts.boxes import Box
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.humans import WorldScale
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints
from shared.errors import InputError, MissingArtifact
from shared.geometry.density_grid import DensityGrid
from shared.geometry.distortion import undistort_points
from shared.stage_context import StageContext, raise_if_cancelled
from shared.store.base import ObjectStore

MAX_DETAILED_WARNINGS = 20


def episode_frames(cameras: CamerasFile) -> list[CameraFrame]:
    """Every frame, registered or not, in time order (`time_s` when every frame has one, else file order)."""
    frames = list(cameras.frames)
    if frames and all(f.time_s is not None for f in frames):
        return sorted(frames, key=lambda f: f.time_s)
    return frames


def frame_times(frames: Sequence[CameraFrame]) -> np.ndarray:
    if frames and all(f.time_s is not None for f in frames):
        return np.array([f.time_s for f in frames], dtype=float)
    return np.arange(len(frames), dtype=float)


def load_cameras(outputs: ObjectStore) -> CamerasFile:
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


@dataclasses.dataclass(frozen=True)
class SetGrid:
    """The NeRF stage's density grid (world unit), read once for the whole stage: E_structure, the support surfaces
    and the scene's set mesh. `grid` is None where there is none (`error` None) or it could not be read (`error`)."""

    grid: DensityGrid | None
    error: str | None = None

    @property
    def untrusted(self) -> str | None:
        """Why the NeRF stage does not trust the grid as the set's geometry (fog reads as furniture); None: trusted."""
        q = None if self.grid is None else self.grid.quality
        return q.reason if q is not None and not q.trusted else None


def read_grid(conf: HumansStageConfig, outputs: ObjectStore, work_dir: Path) -> SetGrid:
    """The density grid at `conf.density_grid_key`, decoded once."""
    if not outputs.exists(conf.density_grid_key):
        return SetGrid(None)
    try:
        return SetGrid(DensityGrid.load(outputs.get_file(conf.density_grid_key, work_dir / "density_grid.npz")))
    except InputError as exc:
        return SetGrid(None, exc.message)


def load_structure(conf: HumansStageConfig, grid: SetGrid, ctx: StageContext,
                   metres_per_unit: float = 1.0) -> StructureTerm | None:
    """E_structure from the density grid, in the metric world (world_scale.metric_grid); None where neither the
    multi-shot nor the monocular fits use it (each fit's own `use_structure`)."""
    if not (conf.monocular.use_structure or conf.multishot.use_structure):
        return None
    if grid.error is not None:
        ctx.warn(f"the density grid could not be used ({grid.error}): structure term off")
        return None
    if grid.grid is None:
        ctx.warn(f"no density grid ({conf.density_grid_key}): bodies are fitted without the structure term "
                 "(E_structure off); run the nerf stage first to keep bodies out of the set's geometry")
        return None
    if grid.untrusted is not None:  # measured by the nerf stage
        ctx.warn(f"the density grid is not trusted as the set's geometry ({grid.untrusted}): structure term off")
        return None
    return StructureTerm(metric_grid(grid.grid, metres_per_unit), conf.structure)


def load_support(conf: HumansStageConfig, grid: SetGrid, outputs: ObjectStore, ctx: StageContext, work_dir: Path,
                 cams: Sequence[Camera], scale: WorldScale | None = None) -> supports.SupportSurfaces | None:
    """The floor and furniture tops that hold monocular bodies, in the metric world of `cams` (`scale`: the world's;
    None: metric): from the density grid when the NeRF stage made one it trusts, else the floor of the SfM points;
    gravity from the cameras' mean up. None where the world's scale is only assumed: a ground contact measures
    depth in metres."""
    mono = conf.monocular
    if not (mono.use_support and mono.use_camera) or not cams:
        return None
    if scale is not None and scale.source == "assumed":
        ctx.warn("the world's scale is unknown: monocular bodies are placed without their ground contact")
        return None
    s = 1.0 if scale is None else scale.metres_per_unit
    try:
        up = supports.cameras_up(cams, mono.support.level_floor)
    except InputError as exc:
        ctx.warn(f"no support surfaces ({exc.message}): monocular depth from body size only")
        return None
    found = None
    if grid.error is not None:
        ctx.warn(f"the density grid could not give support surfaces ({grid.error})")
    elif grid.grid is not None and grid.untrusted is not None:  # fog would read as floors and tables
        ctx.warn("the density grid is not trusted: support surfaces from the SfM points instead")
    elif grid.grid is not None:
        found = supports.from_density(metric_grid(grid.grid, s), up, mono.support, cams)
        if found is None:
            ctx.warn("the density grid holds no floor under the cameras: support surfaces from the SfM points instead")
    if found is None and outputs.exists(keys.SPARSE_POINTS):
        try:
            points = read_ply_points(outputs.get_file(keys.SPARSE_POINTS, work_dir / "points3d.ply"))
        except (ValueError, StopIteration) as exc:
            ctx.warn(f"the SfM points could not be read ({exc}): no support surfaces")
            points = np.zeros((0, 3))
        found = supports.from_points(points * s, up, mono.support, cams)
    if found is None:
        ctx.warn("no floor found (no density grid or SfM points with a floor plane under the cameras): monocular "
                 "bodies are placed by their size alone, not by their ground contact")
    return found


def episode_keypoints(conf: KeypointsConfig, episode_dir: Path | None, outputs: ObjectStore, frames: Sequence[CameraFrame],
                      index: FrameIndex | None, ctx: StageContext) -> tuple[dict[str, KeypointFrame], dict[str, float]]:
    n = len(frames)

    def check(k: int, name: str) -> None:
        raise_if_cancelled(ctx)
        ctx.progress(k / max(n, 1), f"keypoints of {name}")

    faces = FaceCheck(conf.face, ctx.warn)
    if conf.source != "detect":
        t0 = time.perf_counter()
        found = precomputed_keypoints(conf, episode_dir, _source_frames(frames, index), ctx.warn, check)
        t1 = time.perf_counter()
        with faces:  # the frames decoded for the face check alone: its time with the decoding
            found = _face_checked(found, outputs, faces, ctx, check)
        return found, {"keypoints_s": t1 - t0, "face_check_s": time.perf_counter() - t1}
    out: dict[str, KeypointFrame] = {}
    boxes: dict[str, list[Box]] = {}
    workers = max(1, min(conf.workers or usable_cores(), n))
    timings = [DetectionTiming() for _ in range(workers)]  # one per detector: its threads add to it unlocked

    def detect(k: int) -> _Detected:
        with detectors.free() as detector:
            return _detect_stored(detector, outputs, frames[k].image_name)

    laterality = LateralityTrack(conf.laterality)  # in frame order, after the frames are detected on their own
    t0 = time.perf_counter()
    try:
        with ModelPool(lambda t: FreshOnFailure(lambda: KeypointDetector(conf, timings[t])), workers) as detectors:
            with detectors.ordered_map(detect, n, lambda: raise_if_cancelled(ctx)) as detected:
                for k, found in enumerate(detected):
                    frame = frames[k]
                    ctx.progress(k / max(n, 1), f"keypoints of {frame.image_name}")
                    for message in found.warnings:
                        ctx.warn(message)
                    if k and frame.shot != frames[k - 1].shot:
                        laterality.new_sequence()  # the left/right track check compares within a shot only
                    if found.rgb is None:
                        out[frame.image_name] = KeypointFrame(image=frame.image_name)
                        laterality.missed_frame()
                        continue
                    boxes[frame.image_name] = found.boxes
                    out[frame.image_name] = faces.check(found.rgb, laterality.fix(found.frame))
            t_detect = time.perf_counter() - t0
            out = _gaps_filled(conf, out, boxes, frames, detectors.models[0], faces, outputs, ctx)
            t_gaps = time.perf_counter() - t0 - t_detect
    finally:
        faces.close()
    t = DetectionTiming.summed(timings)
    return out, {"keypoints_s": t.boxes_s + t.pose_s, "keypoints_per_frame_s": t.per_frame_s,
                 "person_boxes_s": t.boxes_s, "blazepose_s": t.pose_s, "face_check_s": faces.seconds,
                 "keypoints_wall_s": t_detect, "keypoint_workers": float(workers), "track_gaps_s": t_gaps}


@dataclasses.dataclass(frozen=True)
class _Detected:
    """One stored frame's detection on its own (`KeypointDetector.detect_alone`): its RGB (None: not read, no people),
    keypoints, detector boxes, and the warnings to give in frame order."""

    rgb: np.ndarray | None
    frame: KeypointFrame
    boxes: list[Box]
    warnings: list[str]


def _detect_stored(detector: FreshOnFailure[KeypointDetector], outputs: ObjectStore, name: str) -> _Detected:
    warnings: list[str] = []
    rgb = _stored_rgb(outputs, name, warnings.append)
    if rgb is None:
        return _Detected(None, KeypointFrame(image=name), [], warnings)
    return _Detected(rgb, *_detect(detector, rgb, name, warnings.append), warnings)


def _stored_rgb(outputs: ObjectStore, name: str, warn: Callable[[str], None]) -> np.ndarray | None:
    """A stored frame's RGB, or None with a warning (not in the store, undecodable: no people there)."""
    key = keys.FRAMES_PREFIX + name
    if not outputs.exists(key):
        warn(f"frame {name} is not in the store: no people there")
        return None
    try:
        return decode_rgb(outputs.get_bytes(key), name)
    except InputError as exc:
        warn(f"{exc.message}: no people there")
        return None


def _gaps_filled(conf: KeypointsConfig, found: dict[str, KeypointFrame], boxes: dict[str, list[Box]],
                 frames: Sequence[CameraFrame],
                 detector: FreshOnFailure[KeypointDetector], faces: FaceCheck, outputs: ObjectStore, ctx: StageContext
                 ) -> dict[str, KeypointFrame]:
    """The people a frame missed carried in from nearby frames of its shot (`conf.track_gaps`), face-checked."""
    shots: dict[str, list[str]] = {}
    for f in frames:
        shots.setdefault(f.shot, []).append(f.image_name)

    def find(rgb: np.ndarray, frame: KeypointFrame, source: PersonKeypoints, boxes: Sequence[Box]
             ) -> PersonKeypoints | None:
        try:
            person = detector.call(lambda d: refind(d, rgb, frame, source, boxes, conf.track_gaps))
        except ModelFailure as exc:
            ctx.warn(f"frame {frame.image}: the keypoint model failed twice on a carried box ({exc})")
            return None
        return None if person is None else faces.check(rgb, KeypointFrame(image=frame.image, people=[person])).people[0]

    def read(name: str) -> np.ndarray | None:
        return _stored_rgb(outputs, name, lambda message: None)  # the first pass warned about these frames

    def check(name: str) -> None:
        raise_if_cancelled(ctx)
        ctx.progress(1.0, f"people confirmed from nearby frames in {name}")

    filled, report = fill_track_gaps(list(shots.values()), found, boxes, find, read, conf.track_gaps, check)
    ctx.progress(1.0, f"{report.people} candidate boxes confirmed by the same person in nearby frames of "
                      f"their shot ({report.tries} tries on {report.frames_read} frames)")
    return filled


def _face_checked(found: dict[str, KeypointFrame], outputs: ObjectStore, faces: FaceCheck, ctx: StageContext,
                  check: Callable[[int, str], None]) -> dict[str, KeypointFrame]:
    """Precomputed detections with their face scores, from the stored frames (decoded here only); `check(k, name)`
    before each frame (cancellation, progress)."""
    if not faces.conf.enabled:
        return found
    out, missing = {}, 0
    for k, (name, frame) in enumerate(found.items()):
        check(k, name)
        rgb = _stored_rgb(outputs, name, lambda message: None) if frame.people else None  # counted, not warned each
        missing += bool(frame.people) and rgb is None
        out[name] = frame if rgb is None else faces.check(rgb, frame)
    if missing:
        ctx.warn(f"{missing} frame(s) with people are not in the store or do not decode: no face scores there")
    return out


def _detect(detector: FreshOnFailure[KeypointDetector], rgb: np.ndarray, name: str, warn: Callable[[str], None]
            ) -> tuple[KeypointFrame, list[Box]]:
    """One frame's keypoints on its own (`detect_alone`) and detector boxes; a model failing on it is restarted and
    tried again, and failing twice leaves the frame without people (a warning), not the stage failed."""
    def retried(reason: str) -> None:
        warn(f"frame {name}: the keypoint model failed ({reason}); retried on a fresh instance")

    try:
        return detector.call(lambda d: d.detect_alone(rgb, name), on_retry=retried)
    except ModelFailure as exc:
        warn(f"frame {name}: the keypoint model failed twice ({exc}): no people there")
        return KeypointFrame(image=name), []


def pinhole_people(people: Sequence[PersonKeypoints], frame: CameraFrame) -> list[PersonKeypoints]:
    """The detections as the pinhole camera of the frame's intrinsics sees them: lens distortion removed from
    the seen joints and the box (its corners and edge midpoints undistorted, then bounded). Unchanged for a
    pinhole camera."""
    dist = frame.dist_coeffs()
    if dist is None or frame.intrinsics is None:
        return list(people)
    K = frame.K()
    out = []
    for p in people:
        xy, seen = p.xy(), p.conf() > 0
        xy[seen] = undistort_points(xy[seen], K, dist)
        b = p.box
        xs, ys = [b.x0, 0.5 * (b.x0 + b.x1), b.x1], [b.y0, 0.5 * (b.y0 + b.y1), b.y1]
        edge = np.array([(x, y) for x in xs for y in ys if x != xs[1] or y != ys[1]])
        ub = undistort_points(edge, K, dist)
        box = Box(x0=ub[:, 0].min(), y0=ub[:, 1].min(), x1=ub[:, 0].max(), y1=ub[:, 1].max())
        out.append(p.model_copy(update={"joints": xy.tolist(), "box": box}))
    return out


def warn_skipped(frames: Sequence[KeypointFrame], ctx: StageContext) -> int:
    with_skips = [f for f in frames if f.skipped]
    for f in with_skips[:MAX_DETAILED_WARNINGS]:
        reasons = "; ".join(f"#{s.index}: {s.reason}" for s in f.skipped)
        ctx.warn(f"frame {f.image}: {len(f.skipped)} detection(s) skipped ({reasons})")
    if len(with_skips) > MAX_DETAILED_WARNINGS:
        rest = sum(len(f.skipped) for f in with_skips[MAX_DETAILED_WARNINGS:])
        ctx.warn(f"{rest} more detections skipped in {len(with_skips) - MAX_DETAILED_WARNINGS} more frames")
    return sum(len(f.skipped) for f in frames)
