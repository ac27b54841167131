"""The applications' figures against a generated episode's truth (analytics/gaze.json, analytics/analytics.json).

* gaze, per fitted person matched to a true one (score.match_people): PCGD@20° (share of gaze directions that,
  projected on the image plane, lie within 20° of the true one's projection; the estimate is projected with the
  estimated camera, the truth with the true one), the mean 3D angle between the directions (each in its frame's
  camera, so the world alignment does not enter), and "who looks at whom" top-1: a true person target is hit when
  the predicted target's track is that actor (the actor most of the track's fits matched), a true object target
  when the prediction is the set. On all matched people and on those whose face the camera sees (the true nose and
  eyes visible, the true gaze pointing towards the camera);
* across cuts: of the rays followed from a shot's last frame into the next shot's first, where the looker's true
  target is a person seen in that next frame, the share that land on that person's track;
* cinematography: shot-scale accuracy per matched person against the class the same thresholds give from the true
  joints and the true camera (services/analytics/cinematography/shot_scale.py; the generator has no shot-scale
  intent of its own); horizontal field-of-view error per registered frame; camera-to-pelvis distance error, in
  metres where the analytics are metric, else through the camera alignment's scale (labelled).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from evaluation.episode.score import _expected, score_people, truth_matches
from services.analytics.cinematography.camera import fov_deg
from services.analytics.cinematography.shot_scale import shot_scale
from services.analytics.config import ShotScaleThresholds
from services.analytics.inputs import frame_camera
from services.humans import skeleton
from services.humans.cameras import Camera
from shared.contracts.analytics import AnalyticsFile, GazeFile
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.synthetic_truth import SyntheticTruth, TruthPerson
from shared.geometry.similarity import Similarity

PCGD_DEG = 20.0
FACE = skeleton.joints("nose", "left_eye", "right_eye")


class GazeRows(BaseModel):
    people: int
    pcgd_at_20: float | None
    mean_angular_error_deg: float | None
    targets: int  # true targets that are a person or an object
    target_top1: float | None


class ApplicationsScore(BaseModel):
    gaze_all: GazeRows
    gaze_visible_face: GazeRows
    cut_rays: int  # rays across a cut whose true target is a person seen after the cut
    cut_top1: float | None
    shot_scale_people: int
    shot_scale_accuracy: float | None
    fov_frames: int
    fov_error_deg_median: float | None
    fov_error_deg_max: float | None
    distance_people: int
    distance_error_m_median: float | None
    distance_relative_error_median: float | None
    distance_scale: str  # "world_scale": the analytics' own metres; "camera_alignment": via the similarity's scale


def image_direction(camera: Camera, point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """The 2D direction (pixels) in which `direction` leaves world `point` in the image (the projection's
    derivative)."""
    p, q = camera.to_camera(point[None])[0], camera.R @ direction
    du = camera.K[0, 0] * (q[0] * p[2] - p[0] * q[2]) / p[2] ** 2
    dv = camera.K[1, 1] * (q[1] * p[2] - p[1] * q[2]) / p[2] ** 2
    return np.array([du, dv])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12), -1, 1))))


def _rows(rows: list[tuple[float, float, bool | None]]) -> GazeRows:
    """rows: (image-plane angle, 3D angle, target hit or None when the truth has no target)."""
    img = np.array([r[0] for r in rows])
    ang = np.array([r[1] for r in rows])
    hits = [r[2] for r in rows if r[2] is not None]
    return GazeRows(people=len(rows), pcgd_at_20=float((img <= PCGD_DEG).mean()) if rows else None,
                    mean_angular_error_deg=float(ang.mean()) if rows else None, targets=len(hits),
                    target_top1=float(np.mean(hits)) if hits else None)


@dataclasses.dataclass(frozen=True)
class GazeMatch:
    """One fitted person matched to a true one, with the gaze figures of that person-frame (for the scores and for
    the breakdowns of bench/apps/gaze.py)."""

    image_name: str
    frame: int  # index into humans.frames (and gaze.frames)
    person: int  # index into that frame's people
    track_id: int
    method: str  # the fit's: "multishot" | "monocular"
    source: str  # the gaze's: "body_head" | "face_pnp" | "fused"
    image_angle_deg: float  # between the projected directions (PCGD's)
    angle_deg: float  # 3D, each in its frame's camera
    hit: bool | None  # the target right; None: the truth has no target
    visible_face: bool  # the true nose and eyes visible and the true gaze towards the camera
    truth_towards_camera: bool
    towards_camera: bool  # the estimate's
    truth_direction_camera: np.ndarray  # [3]


def gaze_matches(gaze: GazeFile, humans: HumansFile, estimated: dict, truth: SyntheticTruth,
                 track_actor: dict[int, int]) -> list[tuple[GazeMatch, TruthPerson]]:
    """(match, true person) for every fitted person matched to a true one."""
    true_cams = truth.cameras.by_name()
    actor_id = {a.name: a.actor_id for a in truth.actors}
    out = []
    for index, (fh, fg) in enumerate(zip(humans.frames, gaze.frames)):
        frame = truth.frame(fh.image_name)
        if frame is None:
            continue
        est_cam = frame_camera(estimated[fh.image_name], fh)
        true_cam = Camera.from_frame(true_cams[fh.image_name])
        for d, person in truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people]).items():
            pg = fg.people[d]
            g = np.asarray(person.gaze)
            img = _angle_deg(image_direction(est_cam, np.asarray(pg.origin), np.asarray(pg.direction)),
                             image_direction(true_cam, np.asarray(person.head), g))
            g_cam = true_cam.R @ g
            ang = _angle_deg(np.asarray(pg.direction_camera), g_cam)
            want = person.gaze_target
            hit = None
            if want.kind == "person":
                hit = pg.target.kind == "person" and track_actor.get(pg.target.track_id) == actor_id.get(want.name)
            elif want.kind == "object":
                hit = pg.target.kind == "set"
            towards = bool(g_cam[2] < 0)
            visible = all(person.joint_visible[j] for j in FACE) and towards
            out.append((GazeMatch(image_name=fh.image_name, frame=index, person=d, track_id=fh.people[d].track_id,
                                  method=fh.people[d].method, source=pg.source, image_angle_deg=img, angle_deg=ang,
                                  hit=hit, visible_face=visible, truth_towards_camera=towards,
                                  towards_camera=bool(pg.direction_camera[2] < 0), truth_direction_camera=g_cam),
                        person))
    return out


def track_actors(humans: HumansFile, truth: SyntheticTruth, sim: Similarity) -> dict[int, int]:
    """Each track's actor: the one most of its fits matched."""
    _, votes = score_people(humans, truth, sim)
    return {t: c.most_common(1)[0][0] for t, c in votes.items()}


def score_applications(result_dir: Path, truth: SyntheticTruth, sim: Similarity) -> ApplicationsScore | None:
    result_dir = Path(result_dir)
    paths = [result_dir / "analytics" / "gaze.json", result_dir / "analytics" / "analytics.json",
             result_dir / "humans" / "humans.json", result_dir / "cameras.json"]
    if not all(p.exists() for p in paths):
        return None
    gaze = GazeFile.model_validate_json(paths[0].read_text())
    analytics = AnalyticsFile.model_validate_json(paths[1].read_text())
    humans = HumansFile.model_validate_json(paths[2].read_text())
    estimated = CamerasFile.model_validate_json(paths[3].read_text()).by_name()
    true_cams = truth.cameras.by_name()
    actor_id = {a.name: a.actor_id for a in truth.actors}
    track_actor = track_actors(humans, truth, sim)
    thresholds = ShotScaleThresholds()
    all_rows, face_rows, scale_hits, dist_err, dist_rel = [], [], [], [], []
    metric = analytics.units == "m"
    cin = {f.image_name: f for f in analytics.frames}
    for m, person in gaze_matches(gaze, humans, estimated, truth, track_actor):
        row = (m.image_angle_deg, m.angle_deg, m.hit)
        all_rows.append(row)
        if m.visible_face:
            face_rows.append(row)
        fh = humans.frames[m.frame]
        framing = cin[m.image_name].people[m.person]
        true_cam = Camera.from_frame(true_cams[m.image_name])
        truth_scale = shot_scale(np.asarray(person.joints_world), true_cam, thresholds)[0]
        scale_hits.append(framing.shot_scale == truth_scale)
        if fh.calibrated:
            distance = framing.distance if metric else framing.distance * sim.scale
            dist_err.append(abs(distance - person.distance_m))
            dist_rel.append(abs(distance - person.distance_m) / person.distance_m)
    fov_err = [abs(f.fov_h_deg - fov_deg(Camera.from_frame(true_cams[f.image_name]))[0])
               for f in analytics.frames if f.calibrated and f.image_name in true_cams]
    cut_hits = []
    for cut in gaze.shot_changes:
        fa, fb = truth.frame(cut.frame_a), truth.frame(cut.frame_b)
        looker = track_actor.get(cut.track_id)
        if fa is None or fb is None or looker is None:
            continue
        mine = next((p for p in fa.people if p.actor_id == looker), None)
        if mine is None or mine.gaze_target.kind != "person":
            continue
        wanted = actor_id.get(mine.gaze_target.name)
        if wanted not in {p.actor_id for p in _expected(fb)}:
            continue
        cut_hits.append(cut.lands_on_track is not None and track_actor.get(cut.lands_on_track) == wanted)
    return ApplicationsScore(
        gaze_all=_rows(all_rows), gaze_visible_face=_rows(face_rows), cut_rays=len(cut_hits),
        cut_top1=float(np.mean(cut_hits)) if cut_hits else None, shot_scale_people=len(scale_hits),
        shot_scale_accuracy=float(np.mean(scale_hits)) if scale_hits else None, fov_frames=len(fov_err),
        fov_error_deg_median=float(np.median(fov_err)) if fov_err else None,
        fov_error_deg_max=float(np.max(fov_err)) if fov_err else None, distance_people=len(dist_err),
        distance_error_m_median=float(np.median(dist_err)) if dist_err else None,
        distance_relative_error_median=float(np.median(dist_rel)) if dist_rel else None,
        distance_scale="world_scale" if metric else "camera_alignment")


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _num(x: float | None, unit: str, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}{unit}"


def application_rows(s: ApplicationsScore) -> list[tuple[str, str, str]]:
    """(section, figure, value) rows for the demo's table."""
    rows = []
    for label, g in (("all people", s.gaze_all), ("visible face", s.gaze_visible_face)):
        rows += [("gaze", f"PCGD@20 deg, {label} ({g.people})", _pct(g.pcgd_at_20)),
                 ("gaze", f"mean 3D angular error, {label}", _num(g.mean_angular_error_deg, " deg", 1)),
                 ("gaze", f"looks-at top-1, {label} ({g.targets} targets)", _pct(g.target_top1))]
    rows += [("gaze", f"across cuts: lands on the true target ({s.cut_rays} rays)", _pct(s.cut_top1)),
             ("cinematography", f"shot-scale accuracy ({s.shot_scale_people} person-frames)",
              _pct(s.shot_scale_accuracy)),
             ("cinematography", f"horizontal FoV error median / max ({s.fov_frames} frames)",
              f"{_num(s.fov_error_deg_median, ' deg', 2)} / {_num(s.fov_error_deg_max, ' deg', 2)}"),
             ("cinematography", f"camera-person distance error median, scale from {s.distance_scale} "
                                f"({s.distance_people})",
              f"{_num(s.distance_error_m_median, ' m', 2)} ({_pct(s.distance_relative_error_median)})")]
    return rows
