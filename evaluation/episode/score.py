"""Every figure of a pipeline result against a generated episode's truth.

* cameras: registered share, rotation / centre / focal error after a similarity alignment of the centres
  (shared/geometry/camera_metrics.py); the similarity (SfM world -> truth metres) carries every 3D figure below;
* set: relative depth error against the true depth of the set alone (people's pixels left out) of the NeRF's
  held-out renders (nerf/renders/<stem>_depth.npy) and of its density grid (nerf/density_grid.npz) marched from
  the estimated cameras (the depth where a ray first reaches half opacity);
* 2D: detections (humans/keypoints.json) matched to the true people by their keypoints; detection recall and
  PCK@0.5 (torso-relative, evaluation/humans/metrics.py) over the true visible joints;
* people: per fitted person (humans/humans.json) matched the same way, MPJPE in the aligned world, PA-MPJPE,
  root-relative MPJPE (pelvis subtracted), the pelvis' top-down (floor-plane) error; by fit method;
* re-ID: at every true shot change the predicted matches (humans/reid.json) against the true pairs (actors
  visible in both frames): precision / recall / F1;
* heights: each track's height (humans/people.json) against its actor (the actor most of its fits matched); for
  the heights from a shot change also with the true world scale (each height times the true metres per unit over
  the stage's: what error the body shapes leave) and scale-free (each height over the median of those tracks'
  heights, against the same ratio of their actors' true heights).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import torch
from pydantic import BaseModel

from evaluation.humans.metrics import mpjpe, pa_mpjpe, pck, reid_prf
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile, PeopleFile, ReidFile
from shared.contracts.keypoints import KeypointsFile
from shared.contracts.synthetic_truth import SyntheticTruth, TruthFrame, TruthPerson
from shared.geometry.camera_metrics import rotation_angle_deg
from shared.geometry.density_grid import DensityGrid, ray_termination_depth
from shared.geometry.similarity import Similarity

HIP_L, HIP_R = 11, 12
MATCH_MAX = 0.2  # median keypoint distance over the true person's box diagonal for a detection to be theirs
MIN_VISIBLE_JOINTS = 4  # a true person with fewer visible joints is not expected to be detected or matched


class CameraScore(BaseModel):
    frames: int
    registered: int
    median_rotation_deg: float | None = None
    max_rotation_deg: float | None = None
    median_centre_error_m: float | None = None
    median_focal_error_pct: float | None = None
    scale_truth_per_sfm: float | None = None


class SetScore(BaseModel):
    source: str  # "renders": the NeRF's held-out renders; "density_grid": the grid marched from the SfM cameras
    renders: int  # frames compared
    median_relative_depth_error: float | None = None
    mean_relative_depth_error: float | None = None
    surface_found: float | None = None  # share of the set's pixels where the grid reached half opacity


class DetectionScore(BaseModel):
    true_people: int  # person-frames with at least MIN_VISIBLE_JOINTS visible joints
    detected: int
    recall: float | None
    false_detections: int
    pck_at_0_5: float | None
    joints_counted: int


class PeopleScore(BaseModel):
    method: str
    fits: int
    matched: int
    mpjpe_mm: float | None = None
    pa_mpjpe_mm: float | None = None
    root_relative_mpjpe_mm: float | None = None
    pelvis_top_down_error_cm: float | None = None


class ReidScore(BaseModel):
    shot_changes: int
    precision: float
    recall: float
    f1: float
    true_pairs: int
    predicted_pairs: int


class HeightScore(BaseModel):
    tracks: int
    median_abs_error_cm: float | None
    median_abs_error_cm_shot_change: float | None
    # the shot-change heights rescaled by the true world scale over the stage's (None without people.json's scale)
    median_abs_error_cm_shot_change_true_scale: float | None = None
    # scale-free: |(h / median h) / (true / median true) - 1| over the shot-change tracks, percent
    median_relative_error_pct_shot_change: float | None = None
    per_track: list[dict]


class EpisodeScore(BaseModel):
    cameras: CameraScore
    set: SetScore | None = None  # from the NeRF's held-out renders (none when every frame was trained on)
    set_grid: SetScore | None = None  # from the density grid the fitter uses, every frame's camera
    detections: DetectionScore | None = None
    people: list[PeopleScore] = []
    reid: ReidScore | None = None
    heights: HeightScore | None = None
    applications: "ApplicationsScore | None" = None  # gaze and cinematography (evaluation/episode/applications.py)


def _read(model, path: Path):
    return model.model_validate_json(path.read_text()) if path.exists() else None


def match_people(keypoints: list[np.ndarray], truth: list[TruthPerson]) -> dict[int, int]:
    """Detection index -> index into `truth`: greedy on the median keypoint distance over the true person's
    box diagonal, below MATCH_MAX; `keypoints` each [23, 3] (x, y, confidence)."""
    costs = []
    for d, kp in enumerate(keypoints):
        for t, person in enumerate(truth):
            box = person.amodal_box or person.box
            if box is None:
                continue
            seen = (kp[:, 2] > 0.05) & np.asarray(person.joint_visible)
            if seen.sum() < 3:
                continue
            err = np.linalg.norm(kp[seen, :2] - np.asarray(person.joints_px)[seen], axis=1)
            costs.append((float(np.median(err)) / max(box.diagonal, 1.0), d, t))
    out, used = {}, set()
    for cost, d, t in sorted(costs):
        if cost <= MATCH_MAX and d not in out and t not in used:
            out[d] = t
            used.add(t)
    return out


def _expected(frame: TruthFrame) -> list[TruthPerson]:
    return [p for p in frame.people if sum(p.joint_visible) >= MIN_VISIBLE_JOINTS]


def truth_matches(truth: SyntheticTruth, image_name: str, keypoints: list[np.ndarray]) -> dict[int, TruthPerson]:
    """Detection index -> the true person it is (`match_people` over the frame's expected people), for the
    detections' `keypoints` of one frame, each [23, 3]; {} for a frame the truth does not hold."""
    frame = truth.frame(image_name)
    if frame is None:
        return {}
    people = _expected(frame)
    return {d: people[t] for d, t in match_people(keypoints, people).items()}


def align_cameras(estimated: CamerasFile, truth: CamerasFile) -> tuple[Similarity, list[str]]:
    """The similarity SfM world -> truth world. Rotation: the chordal mean of R_true R_est^T over the frames;
    scale and translation: least squares on the centres given it. (Umeyama on the centres alone, as in
    shared/geometry/camera_metrics.py, leaves the rotation about their line free when the cameras are a few
    recurring rigs standing nearly in a row, which is how a sitcom is filmed.)"""
    est, ref = estimated.by_name(), truth.by_name()
    names = [f.image_name for f in estimated.registered() if f.image_name in ref]
    if len(names) < 2:
        raise ValueError("fewer than two registered frames to align")
    mean = sum(ref[n].c2w()[:3, :3] @ est[n].c2w()[:3, :3].T for n in names)
    u, _, vt = np.linalg.svd(mean)
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    ce = np.array([est[n].c2w()[:3, 3] for n in names]) @ rot.T
    ct = np.array([ref[n].c2w()[:3, 3] for n in names])
    de, dt = ce - ce.mean(0), ct - ct.mean(0)
    scale = float((de * dt).sum() / max((de * de).sum(), 1e-12))
    return Similarity(scale=scale, rotation=rot, translation=ct.mean(0) - scale * ce.mean(0)), names


def score_cameras(estimated: CamerasFile, truth: SyntheticTruth) -> tuple[CameraScore, Similarity | None]:
    registered = len(estimated.registered())
    score = CameraScore(frames=len(truth.frames), registered=registered)
    if registered < 3:
        return score, None
    sim, names = align_cameras(estimated, truth.cameras)
    est, ref = estimated.by_name(), truth.cameras.by_name()
    rot = [rotation_angle_deg(sim.rotation @ est[n].c2w()[:3, :3], ref[n].c2w()[:3, :3]) for n in names]
    centre = [float(np.linalg.norm(sim.apply(est[n].c2w()[:3, 3]) - ref[n].c2w()[:3, 3])) for n in names]
    focal = [100 * abs(est[n].K()[0, 0] - ref[n].K()[0, 0]) / ref[n].K()[0, 0] for n in names]
    return score.model_copy(update=dict(
        median_rotation_deg=float(np.median(rot)), max_rotation_deg=float(np.max(rot)),
        median_centre_error_m=float(np.median(centre)), median_focal_error_pct=float(np.median(focal)),
        scale_truth_per_sfm=sim.scale)), sim


def _relative_depth_errors(est: np.ndarray, frame: TruthFrame, truth_dir: Path) -> np.ndarray:
    """|est - true| / true over the set's pixels (people left out), `est` in truth metres at any resolution."""
    true = np.load(truth_dir / frame.set_depth).astype(np.float32)
    labels = cv2.imread(str(truth_dir / frame.labels), cv2.IMREAD_UNCHANGED)
    size = (est.shape[1], est.shape[0])
    true = cv2.resize(true, size, interpolation=cv2.INTER_AREA)
    people = cv2.resize((labels > 0).astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0
    ok = ~people & np.isfinite(est) & (est > 0) & np.isfinite(true)
    return np.abs(est[ok] - true[ok]) / true[ok]


def _summary(source: str, rel: list[np.ndarray], found: float | None = None) -> SetScore:
    if not rel:
        return SetScore(source=source, renders=0)
    allrel = np.concatenate(rel)
    return SetScore(source=source, renders=len(rel), median_relative_depth_error=float(np.median(allrel)),
                    mean_relative_depth_error=float(np.mean(allrel)), surface_found=found)


def score_set(renders_dir: Path, truth: SyntheticTruth, truth_dir: Path, sim: Similarity) -> SetScore:
    rel = []
    for frame in truth.frames:
        path = renders_dir / f"{Path(frame.image_name).stem}_depth.npy"
        if path.exists() and frame.set_depth is not None:
            rel.append(_relative_depth_errors(np.load(path).astype(float) * sim.scale, frame, truth_dir))
    return _summary("renders", rel)


def grid_depth(grid: DensityGrid, camera, width: int, height: int, opacity: float = 0.5) -> np.ndarray:
    """Camera-space depth [height, width] (grid units) where the ray through each pixel centre of `camera`
    (scaled to width x height) first reaches `opacity` in the density grid (ray_termination_depth); NaN where it
    never does."""
    K = np.diag([width / camera.width, height / camera.height, 1.0]) @ camera.K()
    c2w = camera.c2w()
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T @ c2w[:3, :3].T  # camera z = 1
    length = np.linalg.norm(rays, axis=1)
    corners = grid.index_to_world(np.array([[i, j, k] for i in (0, grid.sigma.shape[0]) for j in
                                            (0, grid.sigma.shape[1]) for k in (0, grid.sigma.shape[2])]))
    far = float(np.max(np.linalg.norm(corners - c2w[:3, 3], axis=1)))
    origins = np.broadcast_to(c2w[:3, 3], rays.shape)
    t = ray_termination_depth(grid, origins, rays / length[:, None], np.full(len(rays), far), opacity)
    depth = t / length  # distance along the unit ray times its camera-z component 1 / length
    return np.where(np.isfinite(depth), depth, np.nan).reshape(height, width)


def score_set_grid(grid: DensityGrid, estimated: CamerasFile, truth: SyntheticTruth, truth_dir: Path,
                   sim: Similarity, frames: int = 8, width: int = 48) -> SetScore:
    """The set's depth from the density grid, marched from the estimated cameras of up to `frames` frames
    spread over the episode."""
    est = estimated.by_name()
    usable = [f for f in truth.frames if f.set_depth is not None and f.image_name in est
              and est[f.image_name].registered and est[f.image_name].camtoworld is not None]
    picked = [usable[i] for i in np.unique(np.linspace(0, len(usable) - 1, min(frames, len(usable))).astype(int))]
    rel, found = [], []
    for frame in picked:
        cam = est[frame.image_name]
        height = max(int(round(width * cam.height / cam.width)), 1)
        depth = grid_depth(grid, cam, width, height) * sim.scale
        found.append(float(np.isfinite(depth).mean()))
        rel.append(_relative_depth_errors(depth, frame, truth_dir))
    return _summary("density_grid", rel, float(np.mean(found)) if found else None)


def score_detections(keypoints: KeypointsFile, truth: SyntheticTruth) -> DetectionScore:
    expected = detected = false = joints = 0
    preds, gts, confs = [], [], []
    for kf in keypoints.frames:
        frame = truth.frame(kf.image)
        if frame is None:
            continue
        people = _expected(frame)
        kps = [np.c_[p.xy(), p.conf()] for p in kf.people]
        matches = match_people(kps, people)
        expected += len(people)
        detected += len(matches)
        false += len(kps) - len(matches)
        matched_truth = {t: d for d, t in matches.items()}
        for t, person in enumerate(people):
            gt = np.asarray(person.joints_px)
            vis = np.asarray(person.joint_visible, float)
            pred = np.where(kps[matched_truth[t]][:, 2:3] > 0, kps[matched_truth[t]][:, :2], -1e6) \
                if t in matched_truth else np.full_like(gt, -1e6)
            preds.append(pred), gts.append(gt), confs.append(vis)
    value, joints = pck(np.array(preds), np.array(gts), np.array(confs)) if preds else (float("nan"), 0)
    return DetectionScore(true_people=expected, detected=detected, recall=detected / expected if expected else None,
                          false_detections=false, pck_at_0_5=None if not np.isfinite(value) else value,
                          joints_counted=joints)


def _nan_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def score_people(humans: HumansFile, truth: SyntheticTruth, sim: Similarity) -> tuple[list[PeopleScore], dict]:
    """Per fit method and all together; also track id -> Counter of matched actors (for heights)."""
    rows: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    fits: Counter = Counter()
    track_actors: dict[int, Counter] = {}
    for fh in humans.frames:
        if truth.frame(fh.image_name) is None:
            continue
        matches = truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people])
        for d, fit in enumerate(fh.people):
            fits[fit.method] += 1
            fits["all"] += 1
            if d not in matches:
                continue
            person = matches[d]
            track_actors.setdefault(fit.track_id, Counter())[person.actor_id] += 1
            pair = (sim.apply(np.asarray(fit.joints_world)), np.asarray(person.joints_world))
            rows.setdefault(fit.method, []).append(pair)
            rows.setdefault("all", []).append(pair)
    out = []
    for method in sorted(fits, key=lambda m: (m != "all", m)):
        pairs = rows.get(method, [])
        row = PeopleScore(method=method, fits=fits[method], matched=len(pairs))
        if pairs:
            pred, gt = np.array([p for p, _ in pairs]), np.array([g for _, g in pairs])
            pel_p, pel_g = pred[:, [HIP_L, HIP_R]].mean(1), gt[:, [HIP_L, HIP_R]].mean(1)
            row = row.model_copy(update=dict(
                mpjpe_mm=_nan_none(1000 * np.nanmean(mpjpe(pred, gt))),
                pa_mpjpe_mm=_nan_none(1000 * np.nanmean(pa_mpjpe(pred, gt))),
                root_relative_mpjpe_mm=_nan_none(1000 * np.nanmean(mpjpe(pred - pel_p[:, None], gt - pel_g[:, None]))),
                pelvis_top_down_error_cm=_nan_none(100 * np.median(np.linalg.norm((pel_p - pel_g)[:, :2], axis=1)))))
        out.append(row)
    return out, track_actors


def score_reid(reid: ReidFile, keypoints: KeypointsFile, truth: SyntheticTruth) -> ReidScore:
    """The stage's matches (humans/reid.json) at the true shot changes."""
    return score_reid_matches({(c.frame_a, c.frame_b): [(m.detection_a, m.detection_b) for m in c.matches]
                               for c in reid.shot_changes}, keypoints, truth)


def score_reid_matches(matches: dict[tuple[str, str], list[tuple[int, int]]], keypoints: KeypointsFile,
                       truth: SyntheticTruth) -> ReidScore:
    """Any matcher's pairs (detection index at frame_a, at frame_b) per shot change (frame_a, frame_b), detection
    indices into humans/keypoints.json, against the true pairs (actors seen in both frames)."""
    kp = {f.image: [np.c_[p.xy(), p.conf()] for p in f.people] for f in keypoints.frames}
    predicted, actual, counted = [], [], 0
    for ci, change in enumerate(truth.shot_changes):
        fa, fb = truth.frame(change.frame_a), truth.frame(change.frame_b)
        pa, pb = _expected(fa), _expected(fb)
        ids_b = {p.actor_id for p in pb}
        actual += [(ci, p.actor_id, p.actor_id) for p in pa if p.actor_id in ids_b]
        counted += 1
        found = matches.get((change.frame_a, change.frame_b))
        if found is None:
            continue
        ma, mb = match_people(kp.get(change.frame_a, []), pa), match_people(kp.get(change.frame_b, []), pb)
        for da, db in found:
            # a detection that is no true person gets an identity of its own: its match is wrong
            ia = pa[ma[da]].actor_id if da in ma else -1 - da
            ib = pb[mb[db]].actor_id if db in mb else -100 - db
            predicted.append((ci, ia, ib))
    prf = reid_prf(predicted, actual)
    return ReidScore(shot_changes=counted, precision=prf.precision, recall=prf.recall, f1=prf.f1,
                     true_pairs=prf.actual, predicted_pairs=prf.predicted)


def score_heights(people: PeopleFile, track_actors: dict[int, Counter], truth: SyntheticTruth,
                  truth_per_unit: float | None = None) -> HeightScore:
    """`truth_per_unit`: the true metres per world unit (the camera alignment's scale), for the true-scale row."""
    height = {a.actor_id: a.height_m for a in truth.actors}
    rescale = None
    if truth_per_unit is not None and people.world_scale is not None:
        rescale = truth_per_unit / people.world_scale.metres_per_unit
    rows = []
    for person in people.people:
        if person.height_m is None or person.track_id not in track_actors:
            continue
        actor = track_actors[person.track_id].most_common(1)[0][0]
        rows.append({"track_id": person.track_id, "actor_id": actor, "height_m": person.height_m,
                     "true_height_m": height[actor], "error_cm": 100 * (person.height_m - height[actor]),
                     "source": person.height_source})
    errs = [abs(r["error_cm"]) for r in rows]
    shot = [r for r in rows if r["source"] == "shot_change"]
    sc = [abs(r["error_cm"]) for r in shot]
    true_scale = relative = None
    if shot and rescale is not None:
        true_scale = float(np.median([abs(100 * (r["height_m"] * rescale - r["true_height_m"])) for r in shot]))
    if len(shot) >= 2:
        est, ref = np.array([r["height_m"] for r in shot]), np.array([r["true_height_m"] for r in shot])
        relative = float(np.median(100 * np.abs((est / np.median(est)) / (ref / np.median(ref)) - 1)))
    return HeightScore(tracks=len(rows), median_abs_error_cm=float(np.median(errs)) if errs else None,
                       median_abs_error_cm_shot_change=float(np.median(sc)) if sc else None,
                       median_abs_error_cm_shot_change_true_scale=true_scale,
                       median_relative_error_pct_shot_change=relative, per_track=rows)


def score_episode(result_dir: Path, truth: SyntheticTruth, truth_dir: Path) -> EpisodeScore:
    """Whatever of the result exists is scored; a missing stage output leaves its section None."""
    result_dir = Path(result_dir)
    estimated = _read(CamerasFile, result_dir / "cameras.json")
    if estimated is None:
        return EpisodeScore(cameras=CameraScore(frames=len(truth.frames), registered=0))
    cameras, sim = score_cameras(estimated, truth)
    score = EpisodeScore(cameras=cameras)
    if sim is None:
        return score
    if (result_dir / "nerf" / "renders").is_dir():
        score.set = score_set(result_dir / "nerf" / "renders", truth, Path(truth_dir), sim)
    if (result_dir / "nerf" / "density_grid.npz").exists():
        score.set_grid = score_set_grid(DensityGrid.load(result_dir / "nerf" / "density_grid.npz"), estimated, truth,
                                        Path(truth_dir), sim)
    keypoints = _read(KeypointsFile, result_dir / "humans" / "keypoints.json")
    if keypoints is not None:
        score.detections = score_detections(keypoints, truth)
    humans = _read(HumansFile, result_dir / "humans" / "humans.json")
    track_actors: dict = {}
    if humans is not None:
        score.people, track_actors = score_people(humans, truth, sim)
    reid = _read(ReidFile, result_dir / "humans" / "reid.json")
    if reid is not None and keypoints is not None:
        score.reid = score_reid(reid, keypoints, truth)
    people = _read(PeopleFile, result_dir / "humans" / "people.json")
    if people is not None:
        score.heights = score_heights(people, track_actors, truth, sim.scale)
    score.applications = score_applications(result_dir, truth, sim)
    return score


from evaluation.episode.applications import ApplicationsScore, score_applications  # noqa: E402  (it imports this module)

EpisodeScore.model_rebuild()
