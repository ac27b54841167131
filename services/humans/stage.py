"""The humans stage: 3D bodies of every person in every frame, with one identity per person.

`main(conf, run)` reads the episode's artifacts from `run.store` (`cameras.json`, `frames.json`, the frames,
and `nerf/density_grid.npz` when the NeRF stage made one) and, for precomputed detections only, the
episode folder `run.episode_dir`; scratch files go to `run.work_dir`. Steps (inputs.py, identity.py,
scheduling.py, documents.py):

1. 2D keypoints of every person in every frame (detected, or OpenPose / COCO files): `humans/keypoints.json`
   (image pixels), each detection with the face detector's `face_score` around its head on the stored frame
   (services/persons/face.py; humans.json carries it for the gaze); where cameras.json gives the frame a lens
   distortion, the fits see them undistorted.
   A frame SfM did not register is fitted uncalibrated (cameras.frame_views): its own camera frame, its
   intrinsics if supplied, else its shot's registered frames' focal, else the default field of view
   (monocular.focal_factor * max(width, height): 53° across the long side at the default 1.0).
2. The world's metric scale (world_scale.py): measured from the people triangulated at shot changes when SfM made
   the cameras, else taken as metric; every fit below runs in metres (the cameras, the density grid and the SfM
   points scaled), and the documents write positions back in the world's unit with `world_scale` beside them.
3. Frames in time order (`time_s` when every frame has one, else the cameras.json order); a shot
   segment is a run of consecutive frames with the same shot id; a shot change is the last frame of
   one segment and the first of the next.
4. Within each segment, detections are tracked frame to frame (`identity.track_within_segments`).
5. At each shot change between calibrated frames, every candidate pair is fitted by multi-shot fitting and matched
   by the Hungarian algorithm with a no-match threshold (`humans/reid.json`); matches merge the
   segments' tracks into one id per person (`reid.assign_identities`). Matched detections keep their
   multi-shot fit; the pair's shape is the person's shape estimate there.
6. Every other detection gets a contextual monocular fit: the frame's camera, the shape of its track
   from the nearest shot change where the track was matched (free shape when there is none),
   E_structure from the density grid when there is one, and the ground contact on the support surfaces
   (floor and furniture tops from the density grid, else the floor of the SfM points, plus a seat under each
   multi-shot fit that sits: support.with_seats); E_structure and the
   ground contact on calibrated frames only (an uncalibrated frame's fit is in its own camera frame).
7. `humans/people.json` (tracks, heights), the sitcoms3D-release exports, GLB (or OBJ) meshes on request,
   `humans/scene.glb` (set, cameras and the busiest calibrated frame's people; exports.py),
   `humans/report.json`, and `humans/humans.json` last (its presence means the stage finished).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import torch

from services.humans import documents, exports, identity, inputs, scheduling, skeleton, world_scale
from services.humans.body.anny import AnnyBody, AnnyConfig
from services.humans.body.interface import BodyModel
from services.humans.body.smpl import SmplBody, SmplConfig
from services.humans.cameras import frame_views
from services.humans.config import HUMANS_PRESETS, HumansStageConfig
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.humans import HumansFile, WorldScale
from shared.contracts.jobs import Stage
from shared.contracts.keypoints import KeypointsFile
from shared.errors import InputError, MissingArtifact
from shared.stage_context import ScaledContext, raise_if_cancelled
from shared.stage_contract import StageRun, StageSpec, StageSummary


class HumansSummary(StageSummary):
    frames: int  # every frame of cameras.json
    uncalibrated_frames: int = 0  # of them, without a registered camera (fitted in their own camera frame)
    detections: int
    detections_skipped: int
    shot_changes: int
    matches: int
    people: int
    multishot_fits: int
    monocular_fits: int
    unfitted: int
    structure_term: bool
    support: bool = False  # monocular fits placed with their ground contact
    world_scale: WorldScale | None = None
    keypoint_source: str
    timings_s: dict[str, float] = {}


def build_body_model(conf: HumansStageConfig) -> BodyModel:
    """The body model the config selects; InputError when SMPL is chosen without usable model files."""
    if conf.body_model == "smpl":
        # The API refuses smpl_model_path (a server path): a server supplies its model through the environment.
        path = conf.smpl_model_path or os.environ.get("SITCOMS3D_SMPL_MODEL_PATH")
        if not path:
            raise InputError('body_model "smpl" needs smpl_model_path (or $SITCOMS3D_SMPL_MODEL_PATH): the SMPL '
                             "model files you are licensed to use (smpl.is.tue.mpg.de); the default body model "
                             '"anny" needs none')
        return SmplBody(Path(path), SmplConfig(gender=conf.smpl_gender))
    return AnnyBody(AnnyConfig(cache_dir=conf.anny_cache_dir))


def main(conf: HumansStageConfig, run: StageRun, *, body: BodyModel | None = None) -> HumansSummary:
    """Run the stage (module docstring). `body`: a body model already built (tests, benchmarks)."""
    previous = torch.get_num_threads()
    if conf.torch_threads is not None:
        torch.set_num_threads(conf.torch_threads)
    try:
        return _run(conf, run, body)
    finally:
        torch.set_num_threads(previous)


def _run(conf: HumansStageConfig, run: StageRun, body: BodyModel | None) -> HumansSummary:
    store, ctx, timings = run.store, run.ctx, {}
    # The body model first: a wrong SMPL path fails before the keypoints are detected.
    ctx.progress(0.0, "loading the body model")
    t0 = time.perf_counter()
    model = body if body is not None else build_body_model(conf)
    timings["body_model_s"] = time.perf_counter() - t0
    frames = inputs.episode_frames(inputs.load_cameras(store))
    if not frames:
        raise MissingArtifact("cameras.json lists no frame: there is nothing to place people in")
    views = frame_views(frames, conf.monocular.focal_factor)
    cams = [v.camera for v in views]
    calibrated = [v.calibrated for v in views]
    if not all(calibrated):
        sources = sorted({v.focal_source for v in views if not v.calibrated})
        ctx.warn(f"{calibrated.count(False)} of {len(frames)} frames have no registered camera: their people are "
                 f"fitted in their own camera frame (focal from: {', '.join(sources)}) and marked calibrated: false")
    index = store.get_model(keys.FRAMES_INDEX, FrameIndex) if store.exists(keys.FRAMES_INDEX) else None

    found, t_kp = inputs.episode_keypoints(conf.keypoints, run.episode_dir, store, frames, index, ScaledContext(ctx, 0.0, 0.3))
    timings.update(t_kp)
    kp_frames = [found[f.image_name] for f in frames]
    skipped = inputs.warn_skipped(kp_frames, ctx)
    store.put_json(keys.HUMANS_KEYPOINTS, KeypointsFile(source=conf.keypoints.source, frames=kp_frames))
    people = [inputs.pinhole_people(kp.people, f) for kp, f in zip(kp_frames, frames)]
    raise_if_cancelled(ctx)

    # The fits run in metres: the world's scale from the people seen at shot changes (SfM cameras), or supplied.
    segments = identity.shot_segments(frames)
    local = identity.track_within_segments(segments, people, conf.tracker)
    scale = world_scale.measure(model, conf.world_scale, conf.multishot.fit.prior.height_mean_m, store, segments,
                                people, local, cams, calibrated, ctx)
    world_cams, cams = cams, world_scale.metric_cameras(cams, scale.metres_per_unit)
    grid = inputs.read_grid(conf, store, run.work_dir)  # decoded once: structure, support, the scene's set
    structure = inputs.load_structure(conf, grid, ctx, scale.metres_per_unit)
    support = inputs.load_support(conf, grid, store, ctx, run.work_dir, cams, scale)

    # Who is who: tracks within shots, matches at shot changes, one id per person.
    times = inputs.frame_times(frames)
    t0 = time.perf_counter()
    changes = identity.fit_shot_changes(model, conf, segments, people, cams, ScaledContext(ctx, 0.32, 0.55), calibrated,
                                        structure, local, times, support)
    timings["multishot_s"] = time.perf_counter() - t0
    n_pairs = sum(r.result.cost.size for r in changes)
    if n_pairs:
        timings["multishot_per_pair_s"] = timings["multishot_s"] / n_pairs
    ids = identity.person_ids(changes, local)
    person_of = {kd: ids[st] for kd, st in local.items()}

    # Bodies: the matched detections keep their multi-shot fit, the rest get monocular fits.
    fits = scheduling.multishot_fits(changes)
    mono = conf.monocular
    if support is None and scale.source != "assumed" and mono.use_support and mono.use_camera:
        support = scheduling.floor_from_fits(model, mono, cams, fits)
        if support is not None:
            ctx.warn("the floor is under the feet of the people placed at shot changes (none in the set's grid or points)")
    support = scheduling.floor_checked_by_fits(model, mono, support, fits)
    support = scheduling.support_with_sitters(model, mono, support, fits)
    shapes = identity.track_shapes(changes, local, ids, times)
    todo = (scheduling.monocular_todo(conf, people, fits, person_of, shapes, times, ctx, calibrated)
            if conf.monocular_fits else [])
    t0 = time.perf_counter()
    segment_of = [s for s, seg in enumerate(segments) for _ in seg]
    fits.update(scheduling.monocular_rounds(model, conf, todo, fits, person_of, segment_of, people, cams, structure,
                                            ScaledContext(ctx, 0.55, 0.92), calibrated, support))
    timings["monocular_s"] = time.perf_counter() - t0
    if todo:
        timings["monocular_per_person_frame_s"] = timings["monocular_s"] / len(todo)

    raise_if_cancelled(ctx)
    ctx.progress(0.92, "writing the people")
    frames_out, unfitted = documents.frame_documents(frames, kp_frames, fits, person_of, views, ctx,
                                                     scale.metres_per_unit)
    reid_doc = documents.reid_file(conf, changes, frames, local, ids)
    people_doc = documents.people_file(frames_out, shapes, scale)
    humans_doc = HumansFile(
        body_model=type(model).__name__, joint_names=list(skeleton.JOINT_NAMES), pose_bones=list(model.pose_names),
        shape_names=list(model.shape_names), structure_term=structure is not None, world_scale=scale,
        frames=frames_out,
    )
    # the world's unit, as cameras.json: the release exports scale it themselves (exports.fit_scale, colmap_rescale)
    cam_by_name = {f.image_name: c for f, c in zip(frames, world_cams)}
    store.put_json(keys.HUMANS_REID, reid_doc)
    store.put_json(keys.HUMANS_PEOPLE, people_doc)
    store.put_json(keys.EXPORT_HUMAN_DATA, exports.human_data(frames_out, found, cam_by_name, model,
                                                              exports.metres_per_unit(humans_doc.world_scale)))
    store.put_json(keys.EXPORT_HUMAN_PAIRS, exports.human_pairs(reid_doc))
    written = [keys.HUMANS_KEYPOINTS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.EXPORT_HUMAN_DATA, keys.EXPORT_HUMAN_PAIRS]
    cameras_doc = CamerasFile(frames=frames)
    if conf.export_meshes:
        written += documents.write_meshes(model, conf, store, frames_out, ScaledContext(ctx, 0.93, 0.99), cameras_doc,
                                          humans_doc.world_scale)
    if any(f.calibrated and f.people for f in frames_out):  # the set, the cameras and the busiest frame's people
        store.put_bytes(keys.HUMANS_SCENE_GLB, exports.scene_glb_from_store(store, model, humans_doc, cameras_doc,
                                                                         run.work_dir, grid=grid.grid))
        written.append(keys.HUMANS_SCENE_GLB)

    multishot_fits = sum(p.method == "multishot" for f in frames_out for p in f.people)
    summary = HumansSummary(
        artifacts=sorted(written + [keys.HUMANS_REPORT, keys.HUMANS]),
        frames=len(frames), uncalibrated_frames=calibrated.count(False), detections=sum(len(p) for p in people), detections_skipped=skipped,
        shot_changes=len(changes), matches=sum(len(c.matches) for c in changes), people=len(people_doc.people),
        multishot_fits=multishot_fits, monocular_fits=sum(len(f.people) for f in frames_out) - multishot_fits,
        unfitted=unfitted, structure_term=structure is not None, support=support is not None, world_scale=scale,
        keypoint_source=conf.keypoints.source,
        timings_s={k: round(v, 4) for k, v in timings.items()},
    )
    store.put_json(keys.HUMANS_REPORT, summary)
    store.put_json(keys.HUMANS, humans_doc)  # last: its presence means the stage finished
    return summary


SPEC = StageSpec(
    name=Stage.HUMANS,
    config=HumansStageConfig,
    main=main,
    # Also conf.density_grid_key (nerf/density_grid.npz) when the nerf stage made one: E_structure is off without
    # it; the support surfaces come from it, else from keys.SPARSE_POINTS when the sfm stage made them.
    reads=(keys.CAMERAS, keys.FRAMES_INDEX, keys.FRAMES_PREFIX),
    writes=(keys.HUMANS_KEYPOINTS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.EXPORT_HUMAN_DATA, keys.EXPORT_HUMAN_PAIRS,
            keys.HUMANS_MESHES_PREFIX, keys.HUMANS_SCENE_GLB, keys.HUMANS_REPORT, keys.HUMANS),
    requires=(Stage.SFM,),
    reads_media=True,  # precomputed keypoints (OpenPose / COCO files) live in the episode folder
    presets=HUMANS_PRESETS,
    done_key=keys.HUMANS,
)
