"""Generate a small synthetic TV episode with ground truth: images, person masks, cameras and geometry.

Layout under out_dir:
  images/<shot>_<k>.png, masks/<shot>_<k>.png (255 = person), episode.json (EpisodeManifest),
  ground_truth/cameras.json (CamerasFile), ground_truth/scene.json (SceneFile),
  ground_truth/depth/<shot>_<k>.npy (float32 depth of the set alone, optional).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, Field, model_validator

from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.frames import EpisodeManifest, ManifestFrame
from shared.geometry.conventions import look_at
from shared.synthetic.occluders import FOOTPRINT_RADIUS_M, PersonPose, PersonShape
from shared.synthetic.render import CoverageProbe, PinholeCamera, SceneRenderer
from shared.synthetic.scene import StaticScene, make_living_room

SCENE_SCHEMA = "sitcoms3d.synthetic_scene/v1"


class SyntheticEpisodeConfig(BaseModel):
    seed: int = 0
    width: int = Field(640, ge=16)
    height: int = Field(480, ge=16)
    n_shots: int = Field(6, ge=1)
    frames_per_shot: int = Field(3, ge=1)
    n_occluders: int = Field(2, ge=0)
    focal_range: tuple[float, float] = (0.7, 1.6)  # focal length in units of the image width
    arc_deg: float = Field(90.0, ge=0, le=170)  # spread of the shots' viewing directions around the set
    camera_distance_m: tuple[float, float] = (2.4, 3.8)  # from the region of interest, shortest to longest lens
    camera_height_m: tuple[float, float] = (1.2, 1.8)
    dolly_m: float = 0.12  # camera travel within a shot, first to last frame
    pan_deg: float = 2.0  # camera pan within a shot, first to last frame
    frame_interval_s: float = 0.5
    walk_step_m: tuple[float, float] = (0.15, 0.3)  # how far a person moves between frames
    occluder_coverage: tuple[float, float] = (0.05, 0.25)  # wanted share of each image covered by people
    supersample: int = Field(2, ge=1, le=4)
    texels_per_m: float = Field(200.0, gt=0)
    write_depth: bool = True

    @model_validator(mode="after")
    def _ranges(self) -> "SyntheticEpisodeConfig":
        for name in ("focal_range", "camera_distance_m", "camera_height_m", "walk_step_m", "occluder_coverage"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: {lo} > {hi}")
        return self


class SceneFile(BaseModel):
    """`ground_truth/scene.json`: the set and where every person stands in every frame."""

    schema_: Literal["sitcoms3d.synthetic_scene/v1"] = Field(SCENE_SCHEMA, alias="schema")
    units: Literal["m"] = "m"
    up_axis: Literal["z"] = "z"
    static: StaticScene
    frames: list["OccluderFrame"]

    model_config = {"populate_by_name": True}


class OccluderFrame(BaseModel):
    image_name: str
    shot: str
    time_s: float
    people: list[PersonPose]
    coverage: float  # share of the image's pixels showing a person (mask area / image area)


SceneFile.model_rebuild()


class SyntheticEpisode(BaseModel):
    root: Path
    manifest_path: Path
    cameras_path: Path
    scene_path: Path
    images: list[Path]
    masks: list[Path]
    depths: list[Path]
    cameras: CamerasFile
    scene: StaticScene
    occluders: list[OccluderFrame]
    seconds: float


@dataclass(frozen=True)
class ShotPlan:
    shot: str
    K: np.ndarray
    camtoworlds: list[np.ndarray]


def _rotate_about(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def plan_shots(scene: StaticScene, config: SyntheticEpisodeConfig, rng: np.random.Generator) -> list[ShotPlan]:
    """One camera setup per shot on an arc facing the region of interest; a small dolly and pan inside a shot."""
    roi = scene.region_of_interest()
    n = config.n_shots
    half = np.radians(config.arc_deg) / 2
    # stratified angles and focal lengths so the arc and the focal range are covered, shot order shuffled
    angles = np.linspace(-half, half, n) + rng.uniform(-0.3, 0.3, n) * (2 * half / max(n, 2))
    lo_f, hi_f = config.focal_range
    focals = (np.linspace(lo_f, hi_f, n) + rng.uniform(-0.3, 0.3, n) * (hi_f - lo_f) / max(n, 2))
    focals = rng.permutation(focals) * config.width
    order = rng.permutation(n)
    margin = 0.3
    room_lo, room_hi = scene.room.lo(), scene.room.hi()
    shots = []
    for i, a in enumerate(angles[order]):
        # longer lenses stand further back, as on a set, so every shot frames a similar region
        zoom = (focals[i] / config.width - lo_f) / max(hi_f - lo_f, 1e-9)
        d_lo, d_hi = config.camera_distance_m
        dist = d_lo + (d_hi - d_lo) * np.clip(zoom + rng.uniform(-0.15, 0.15), 0, 1)
        pos = roi + dist * np.array([np.sin(a), -np.cos(a), 0.0])
        pos[2] = room_lo[2] + rng.uniform(*config.camera_height_m)
        pos = np.clip(pos, room_lo + margin, room_hi - margin)
        target = roi + np.r_[rng.uniform(-0.35, 0.35, 2), rng.uniform(-0.15, 0.25)]
        start = look_at(pos, target, roll=rng.uniform(-0.02, 0.02))
        dolly_dir = np.r_[rng.normal(size=2), 0.2 * rng.normal()]
        dolly = config.dolly_m * dolly_dir / np.linalg.norm(dolly_dir)
        pan = np.radians(config.pan_deg) * rng.choice([-1.0, 1.0])
        f = focals[i]
        K = np.array([[f, 0.0, config.width / 2], [0.0, f, config.height / 2], [0.0, 0.0, 1.0]])
        c2ws = []
        for k in range(config.frames_per_shot):
            s = k / max(config.frames_per_shot - 1, 1) - 0.5
            m = start.copy()
            m[:3, :3] = _rotate_about(np.array([0.0, 0.0, 1.0]), pan * s) @ start[:3, :3]
            m[:3, 3] = np.clip(start[:3, 3] + dolly * s, room_lo + 0.1, room_hi - 0.1)
            c2ws.append(m)
        shots.append(ShotPlan(shot=f"shot{i:02d}", K=K, camtoworlds=c2ws))
    return shots


_PERSON_AREA_M2 = 0.65  # rough silhouette area of a 1.75 m person


def _candidate_walks(scene: StaticScene, config: SyntheticEpisodeConfig, shot: ShotPlan, shape: PersonShape,
                     share: float, avoid: list[np.ndarray], rng: np.random.Generator,
                     m: int = 48) -> list[tuple[np.ndarray, float]]:
    """Valid straight walks (floor positions per frame, heading) for one person, most promising first.

    Most start on a ray through the image at the distance where the person would cover about `share`
    of the frame; some anywhere along such a ray; a few anywhere on the floor.
    """
    cams = np.array([c2w[:3, 3] for c2w in shot.camtoworlds])
    mid = shot.camtoworlds[len(cams) // 2]
    n_frames = len(cams)
    area = _PERSON_AREA_M2 * (shape.height / 1.75) ** 2
    dist = shot.K[0, 0] * np.sqrt(area / (share * config.width * config.height)) * rng.uniform(0.8, 1.25, m)
    cols = rng.uniform(-0.1, 1.1, m) * config.width  # partly out of frame is fine
    rays = np.linalg.inv(shot.K) @ np.stack([cols, np.full(m, config.height / 2), np.ones(m)])
    dirs = (mid[:3, :3] @ rays)[:2].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    room_lo, room_hi = scene.room.lo()[:2] + 0.5, scene.room.hi()[:2] - 0.5
    with np.errstate(divide="ignore"):
        exit_t = np.where(dirs > 0, (room_hi - mid[:2, 3]) / dirs, (room_lo - mid[:2, 3]) / dirs).min(axis=1)
    dist = np.minimum(dist, exit_t * rng.uniform(0.6, 1.0, m))
    spread = rng.random(m) < 0.3
    dist[spread] = rng.uniform(1.5, np.maximum(exit_t[spread], 1.6))
    centres = mid[:2, 3] + dist[:, None] * dirs
    anywhere = rng.random(m) < 0.15
    centres[anywhere] = rng.uniform(scene.room.lo()[:2], scene.room.hi()[:2], (int(anywhere.sum()), 2))
    # across the view or along it (which keeps a person at the frame's edge there)
    along = np.arctan2(dirs[:, 0], dirs[:, 1])
    headings = along + rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], m) + rng.normal(scale=0.3, size=m)
    steps = rng.uniform(*config.walk_step_m, m)
    k = np.arange(n_frames) - (n_frames - 1) / 2
    paths = centres[:, None] + (k[None, :, None] * steps[:, None, None]
                                * np.stack([np.sin(headings), np.cos(headings)], -1)[:, None])
    r = FOOTPRINT_RADIUS_M * shape.height / 1.75
    ok = scene.free_floor(paths.reshape(-1, 2), r + 0.05).reshape(m, n_frames).all(axis=1)
    ok &= np.all(np.linalg.norm(paths[:, :, None] - cams[None, None, :, :2], axis=-1) > 1.2, axis=(1, 2))
    for other in avoid:
        ok &= np.all(np.linalg.norm(paths - other, axis=-1) > 2 * r + 0.1, axis=1)
    order = np.flatnonzero(ok & ~anywhere).tolist() + np.flatnonzero(ok & anywhere).tolist()
    return [(paths[i], float(headings[i])) for i in order]


def _poses(path: np.ndarray, heading: float, pid: int, shape: PersonShape, seed: int,
           rng: np.random.Generator) -> list[PersonPose]:
    phase = rng.uniform(0, 2 * np.pi)
    return [PersonPose(person_id=pid, x=float(x), y=float(y), yaw=-heading, shape=shape,
                       stride=float(0.18 * np.sin(phase + i * np.pi * 0.8)), appearance_seed=seed * 1000 + pid)
            for i, (x, y) in enumerate(path)]


def _place_people(scene: StaticScene, config: SyntheticEpisodeConfig, shot: ShotPlan, shapes: list[PersonShape],
                  probes: list[CoverageProbe], rng: np.random.Generator) -> tuple[list[list[PersonPose]], float]:
    """Greedy: people one after the other, each on the first candidate walk that keeps the covered
    share in range in every frame, else on the closest miss. Returns poses per frame and the miss."""
    n = len(shapes)
    lo, hi = config.occluder_coverage
    margin = 0.2 * (hi - lo)  # the low-res estimate is rough: aim inside the range
    frames: list[list[PersonPose]] = [[] for _ in shot.camtoworlds]
    paths: list[np.ndarray] = []
    err = 0.0
    for pid, shape in enumerate(shapes):
        # the first person may take most of the range: a long-lens frame has room for little more than one
        want_lo, want_hi = (lo + margin) * (pid + 1) / n, hi - margin
        best, err = None, np.inf
        for _ in range(4):
            for path, heading in _candidate_walks(scene, config, shot, shape, (lo + hi) / 2 / n, paths, rng)[:16]:
                poses = _poses(path, heading, pid, shape, config.seed, rng)
                cov = np.array([pr.coverage(fr + [p]) for pr, fr, p in zip(probes, frames, poses)])
                own = cov if pid == 0 else np.array([pr.coverage([p]) for pr, p in zip(probes, poses)])
                e = float(np.sum(np.maximum(want_lo - cov, 0) + np.maximum(cov - want_hi, 0)))
                e += 0.5 * float(np.sum(np.maximum(0.01 - own, 0)))  # each person in every frame, if possible
                if e < err:
                    best, err = (path, poses), e
                if e == 0:
                    break
            if err == 0:
                break
        if best is None:
            raise RuntimeError(f"found no free floor for person {pid} in view of {shot.shot}")
        paths.append(best[0])
        for fr, p in zip(frames, best[1]):
            fr.append(p)
    return frames, err


def plan_occluders(scene: StaticScene, renderer: SceneRenderer, config: SyntheticEpisodeConfig,
                   shots: list[ShotPlan], rng: np.random.Generator) -> list[list[list[PersonPose]]]:
    """Per shot, per frame, the people's poses, so that people cover a share of every frame within
    `config.occluder_coverage` (measured on a low-resolution trace)."""
    shapes = [PersonShape.from_height(float(rng.uniform(1.6, 1.9))) for _ in range(config.n_occluders)]
    plans = []
    for shot in shots:
        scale = min(1.0, 128 / config.width)  # a 128-pixel-wide trace is enough to judge coverage
        probes = [renderer.coverage_probe(PinholeCamera(shot.K, c2w, config.width, config.height), scale=scale)
                  for c2w in shot.camtoworlds]
        best, best_err = None, np.inf
        for _ in range(3):
            frames, err = _place_people(scene, config, shot, shapes, probes, rng)
            if err < best_err:
                best, best_err = frames, err
            if err == 0:
                break
        plans.append(best)
    return plans


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = image[..., ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), np.ascontiguousarray(bgr)):
        raise OSError(f"could not write {path}")


def generate_episode(out_dir: Path, config: SyntheticEpisodeConfig | None = None) -> SyntheticEpisode:
    config = config or SyntheticEpisodeConfig()
    started = time.perf_counter()
    out_dir = Path(out_dir)
    rng = np.random.default_rng(config.seed)
    scene = make_living_room(rng, texels_per_m=config.texels_per_m)
    renderer = SceneRenderer(scene)
    shots = plan_shots(scene, config, rng)
    people_plans = plan_occluders(scene, renderer, config, shots, rng)

    manifest, cam_frames, occ_frames = [], [], []
    images, masks, depths = [], [], []
    index = 0
    for shot, plan in zip(shots, people_plans):
        for k, (c2w, people) in enumerate(zip(shot.camtoworlds, plan)):
            name = f"{shot.shot}_{k}"
            time_s = round(index * config.frame_interval_s, 6)
            index += 1
            cam = PinholeCamera(shot.K, c2w, config.width, config.height)
            result = renderer.render(cam, people, supersample=config.supersample)
            image_rel, mask_rel = f"images/{name}.png", f"masks/{name}.png"
            _write_png(out_dir / image_rel, result.rgb)
            _write_png(out_dir / mask_rel, result.occluder_mask.astype(np.uint8) * 255)
            images.append(out_dir / image_rel)
            masks.append(out_dir / mask_rel)
            if config.write_depth:
                depth_path = out_dir / "ground_truth" / "depth" / f"{name}.npy"
                depth_path.parent.mkdir(parents=True, exist_ok=True)
                np.save(depth_path, result.static_depth)
                depths.append(depth_path)
            manifest.append(ManifestFrame(image=image_rel, shot=shot.shot, time_s=time_s, mask=mask_rel))
            cam_frames.append(CameraFrame(
                image_name=image_rel, width=config.width, height=config.height,
                intrinsics=shot.K.tolist(), camtoworld=c2w.tolist(), registered=True, shot=shot.shot,
                time_s=time_s))
            occ_frames.append(OccluderFrame(image_name=image_rel, shot=shot.shot, time_s=time_s,
                                            people=people, coverage=float(result.occluder_mask.mean())))

    cameras = CamerasFile(frames=cam_frames)
    manifest_path = out_dir / "episode.json"
    manifest_path.write_text(EpisodeManifest(frames=manifest).model_dump_json(indent=1))
    gt = out_dir / "ground_truth"
    gt.mkdir(parents=True, exist_ok=True)
    cameras_path = gt / "cameras.json"
    cameras_path.write_text(cameras.to_json())
    scene_path = gt / "scene.json"
    scene_path.write_text(SceneFile(static=scene, frames=occ_frames).model_dump_json(by_alias=True, indent=1))
    return SyntheticEpisode(
        root=out_dir, manifest_path=manifest_path, cameras_path=cameras_path, scene_path=scene_path,
        images=images, masks=masks, depths=depths, cameras=cameras, scene=scene, occluders=occ_frames,
        seconds=time.perf_counter() - started)


def load_scene_file(path: Path) -> SceneFile:
    return SceneFile.model_validate_json(Path(path).read_text())


def load_static_scene(path: Path) -> StaticScene:
    """The static set from a `ground_truth/scene.json`."""
    return load_scene_file(path).static
