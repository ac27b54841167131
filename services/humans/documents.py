"""What the humans stage writes: `humans/humans.json` (every fitted person in every frame), `humans/reid.json`,
`humans/people.json`, the sitcoms3D-release exports (exports.py) and, on request, one mesh per person per frame."""

from __future__ import annotations

import numpy as np
import torch

from services.humans import exports
from services.humans.body.interface import BodyModel
from services.humans.cameras import Camera, FrameView
from services.humans.config import HumansStageConfig
from services.humans.identity import Local, ShotChangeFit
from services.humans.scheduling import FittedDetection
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.humans import (BodyParameters, FrameHumans, PeopleFile, Person, PersonFit, ReidFile, ReidMatch,
                                     ShotChange, WorldScale)
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints
from shared.stage_context import StageContext, raise_if_cancelled
from shared.store.base import ObjectStore


def person_fit(fit: FittedDetection, track_id: int, detection: int, person: PersonKeypoints, cam: Camera,
               calibrated: bool = True, metres_per_unit: float = 1.0) -> PersonFit | None:
    """The document of one fit made in the metric world, its positions written in the world's unit (`cam`: the
    frame's camera in the world's unit). An uncalibrated frame's fit stays in its own metric camera frame
    (exports.fit_scale reads it so)."""
    p = fit.params
    values = [fit.joints, p.pose.numpy(), p.orient.numpy(), p.transl.numpy(), p.shape.numpy()]
    if not all(np.all(np.isfinite(v)) for v in values) or not np.isfinite(fit.reproj_px) or not fit.height > 0:
        return None
    unit = exports.fit_scale(calibrated, metres_per_unit)
    joints = fit.joints / unit
    return PersonFit(
        track_id=track_id, detection=detection, box=person.box,
        keypoints=np.concatenate([person.xy(), person.conf()[:, None]], 1).round(3).tolist(),
        params=BodyParameters(orient=p.orient[0].tolist(), transl=(p.transl[0] / unit).tolist(),
                              pose=p.pose[0].tolist(), shape=p.shape[0].tolist()),
        joints_world=joints.round(5).tolist(), joints_camera=cam.to_camera(joints).round(5).tolist(),
        height_m=fit.height, reprojection_error_px=max(fit.reproj_px, 0.0), cost=max(fit.cost, 0.0),
        method=fit.method, shape_from=fit.shape_from, calibrated=calibrated, flipped=fit.flipped,
        face_score=person.face_score,
        support_gap_m=None if fit.support_gap_m is None or not np.isfinite(fit.support_gap_m) else round(fit.support_gap_m, 4),
    )


def frame_documents(frames: list[CameraFrame], kp_frames: list[KeypointFrame], fits: dict[tuple[int, int], FittedDetection],
                    person_id: dict[tuple[int, int], int], views: list[FrameView], ctx: StageContext,
                    metres_per_unit: float = 1.0) -> tuple[list[FrameHumans], int]:
    """The people of every frame (humans.json's frames) and how many detections had no usable fit; `fits` made in
    the metric world, `views` in the world's unit."""
    frames_out: list[FrameHumans] = []
    unfitted = 0
    for k, frame in enumerate(frames):
        view = views[k]
        fh = FrameHumans(image_name=frame.image_name, shot=frame.shot, time_s=frame.time_s, calibrated=view.calibrated,
                         focal_px=view.focal_px, focal_source=view.focal_source,
                         skipped=[f"#{s.index}: {s.reason}" for s in kp_frames[k].skipped])
        for d, person in enumerate(kp_frames[k].people):
            if (k, d) not in fits:  # the stage fitted the shot changes only (monocular_fits off)
                unfitted += 1
                fh.skipped.append(f"detection {d}: no multi-shot fit, and monocular fits are off")
                continue
            pf = person_fit(fits[(k, d)], person_id[(k, d)], d, person, view.camera, view.calibrated, metres_per_unit)
            if pf is None:
                unfitted += 1
                fh.skipped.append(f"detection {d}: the fit did not converge to finite values")
                ctx.warn(f"frame {frame.image_name}: detection {d} could not be fitted")
                continue
            fh.people.append(pf)
        frames_out.append(fh)
    return frames_out, unfitted


def reid_file(conf: HumansStageConfig, changes: list[ShotChangeFit], frames: list[CameraFrame], local: Local, identity: dict) -> ReidFile:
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


def people_file(frames_out: list[FrameHumans], shapes: dict[int, list], scale: WorldScale | None = None) -> PeopleFile:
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
    return PeopleFile(world_scale=scale, people=people)


def write_meshes(model: BodyModel, conf: HumansStageConfig, outputs: ObjectStore, frames_out: list[FrameHumans],
                  ctx: StageContext, cameras: CamerasFile, scale: WorldScale | None) -> list[str]:
    """One body per person per frame (exports.body_files): viewer GLB and SfM-world GLB, or OBJ."""
    written = []
    faces = model.faces
    view = exports.viewer_frame(cameras, scale) if cameras.registered() else None
    for k, fh in enumerate(frames_out):
        raise_if_cancelled(ctx)
        if not fh.people:
            continue
        ctx.progress(k / len(frames_out), f"meshes of {fh.image_name}")
        verts = exports.mesh_vertices(model, fh.people, exports.metres_per_unit(scale))
        for fit, v in zip(fh.people, verts):
            stem = f"{keys.HUMANS_MESHES_PREFIX}{fh.image_name}/person_{fit.track_id:03d}_det{fit.detection}"
            for key, data in exports.body_files(stem, v, faces, fit, view, conf.mesh_format).items():
                outputs.put_bytes(key, data)
                written.append(key)
    return written
