"""Generate a sitcom episode with its truth.

Layout under out_dir:
  episode/images/<shot>_<k>.png, episode/episode.json (EpisodeManifest: shots, times; no masks: the product
      finds people itself)  -- the pipeline's input
  video/episode.mp4  -- the same frames as H.264 (an episode folder of its own): each held for video_repeat(fps)
      video frames (about 24 fps), so rendered frame k shows from time k / fps
  truth/truth.json (sitcoms3d.synthetic_truth/v1, shared/contracts/synthetic_truth.py), truth/cameras.json,
  truth/depth/<frame>.npy (set alone), truth/labels/<frame>.png (person labels)
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np

from services.humans import skeleton
from services.humans.body.anny import ANNY_POSE_BONES, ANNY_SHAPE_NAMES, AnnyBody
from services.nerf.threads import torch_threads
from shared.contracts.boxes import Box
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.frames import EpisodeManifest, ManifestFrame
from shared.contracts.synthetic_truth import (GAZE_TARGET_DEG, GazeTarget, ShotChangeFrames, SyntheticTruth,
                                              TruthActor, TruthBody, TruthFrame, TruthObject, TruthPerson, TruthShot)
from shared.synthetic.render import PinholeCamera, SceneRenderer
from shared.synthetic.scene import make_living_room
from shared.synthetic.sitcom.cast import Cast, PosedActor
from shared.synthetic.sitcom.config import SitcomEpisodeConfig, SitcomSeasonConfig
from shared.synthetic.sitcom.direction import (GAZE_OBJECTS, ActorAt, aim_shots, make_rigs, object_point,
                                               plan_actors, plan_shots, seat_height, shot_cameras)
from shared.synthetic.sitcom.mesh_render import cast_people, compose


@dataclasses.dataclass(frozen=True)
class SitcomEpisode:
    root: Path
    episode_dir: Path  # the pipeline's input (frames + episode.json)
    video: Path | None
    truth_path: Path
    truth: SyntheticTruth
    seconds: float
    timings: dict[str, float] = dataclasses.field(default_factory=dict)  # seconds per step (posing, set, ...)


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = image[..., ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), np.ascontiguousarray(bgr)):
        raise OSError(f"could not write {path}")


def _pose_actor(cast: Cast, scene, at: ActorAt, actor, look_at: np.ndarray | None) -> PosedActor:
    base = cast.base_pose(walk_phase=at.walk_phase, seated=at.seated)
    return cast.pose(actor, at.position, at.yaw, base, look_at, seat_z=seat_height(scene) if at.seated else None)


def _target_point(scene, heads: dict[str, np.ndarray], at: ActorAt) -> np.ndarray:
    return heads[at.target_name] if at.target_kind == "person" else object_point(scene, at.target_name)


def _box_of(mask: np.ndarray) -> Box | None:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return Box(x0=float(xs.min()), y0=float(ys.min()), x1=float(xs.max() + 1), y1=float(ys.max() + 1))


def _truth_person(posed: PosedActor, camera: PinholeCamera, layer, p: int, set_depth: np.ndarray,
                  gaze_target: GazeTarget, action: str) -> TruthPerson | None:
    uv, z = camera.project(posed.joints)
    if np.all(z <= 0.05):
        return None
    h, w = camera.height, camera.width
    inside = (z > 0.05) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    visible = np.zeros(len(z), bool)
    for j in np.flatnonzero(inside):
        r, c = int(uv[j, 1]), int(uv[j, 0])
        others = np.delete(layer.depth[r, c], p)
        nearest_other = min(float(set_depth[r, c]), float(others.min(initial=np.inf)))
        visible[j] = nearest_other > z[j] - 0.02
    vuv, vz = camera.project(posed.vertices)
    front = vz > 0.05
    amodal = None
    if front.any():
        lo = np.clip(vuv[front].min(0), 0, [w, h])
        hi = np.clip(vuv[front].max(0), 0, [w, h])
        amodal = Box(x0=lo[0], y0=lo[1], x1=hi[0], y1=hi[1]) if np.all(hi > lo) else None
    mask = layer.labels == p + 1
    visible_pixels = int(mask.sum())
    if visible_pixels == 0 and not inside.any():
        return None
    return TruthPerson(
        actor_id=posed.actor.actor_id, name=posed.actor.name, joints_world=posed.joints.tolist(),
        joints_px=np.where(np.isfinite(uv), uv, 0.0).tolist(), joints_depth=z.tolist(),
        joint_visible=visible.tolist(), box=_box_of(mask), amodal_box=amodal, visible_pixels=visible_pixels,
        unoccluded_pixels=int(round(layer.unoccluded_pixels[p])),
        distance_m=float(np.linalg.norm(posed.pelvis - camera.centre)), head=posed.head.tolist(),
        gaze=posed.gaze.tolist(), gaze_target=gaze_target, action=action,
        body=TruthBody(orient=posed.orient.tolist(), transl=posed.transl.tolist(), pose=posed.pose.tolist(),
                       phenotype=posed.actor.phenotype.tolist()))


def _gaze_target(posed: PosedActor, wanted: np.ndarray, at: ActorAt) -> GazeTarget:
    d = wanted - posed.head
    angle = np.degrees(np.arccos(np.clip(d @ posed.gaze / max(np.linalg.norm(d), 1e-9), -1, 1)))
    return GazeTarget(kind=at.target_kind, name=at.target_name) if angle <= GAZE_TARGET_DEG else GazeTarget(kind="none")


VIDEO_FPS = 24.0


def video_repeat(fps: float) -> int:
    """Video frames per rendered frame: the mp4 runs at about VIDEO_FPS, so that a shot of a second or more is
    longer than the ingest's shortest shot (`min_shot_frames`, 15) and every cut is found in the video."""
    return max(1, int(round(VIDEO_FPS / fps)))


def _write_video(path: Path, frames: list[Path], fps: float, size: tuple[int, int]) -> None:
    import imageio_ffmpeg

    path.parent.mkdir(parents=True, exist_ok=True)
    repeat = video_repeat(fps)
    writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps * repeat, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=2, quality=8, ffmpeg_log_level="error")
    writer.send(None)
    for f in frames:
        image = np.ascontiguousarray(cv2.imread(str(f))[..., ::-1])
        for _ in range(repeat):
            writer.send(image)
    writer.close()


def generate_sitcom_episode(out_dir: Path, config: SitcomEpisodeConfig | None = None, body: AnnyBody | None = None,
                            progress: bool = False) -> SitcomEpisode:
    """Render the episode (see module docstring). `body`: a built AnnyBody to reuse (one per process)."""
    # posing runs many tiny torch ops: one thread is 3x faster than two here, and far faster on a busy machine
    with torch_threads(1, max_threads=1, every_s=0.0):
        return _generate(Path(out_dir), config or SitcomEpisodeConfig(), body, progress)


def _generate(out_dir: Path, config: SitcomEpisodeConfig, body: AnnyBody | None, progress: bool) -> SitcomEpisode:
    started = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(step: str, since: float) -> float:
        now = time.perf_counter()
        timings[step] = timings.get(step, 0.0) + now - since
        return now

    episode_dir, truth_dir = out_dir / "episode", out_dir / "truth"
    rng = np.random.default_rng(config.seed)
    scene = make_living_room(np.random.default_rng(config.set_seed if config.set_seed is not None else config.seed),
                             texels_per_m=config.texels_per_m)
    renderer = SceneRenderer(scene)
    cast = Cast(body if body is not None else AnnyBody())
    actors = cast.cast(config.n_actors, config.actor_height_m, rng)
    colours = {a.actor_id: cast.vertex_colours(a, config.seed) for a in actors}
    rigs = make_rigs(scene, config, rng)
    shots = plan_shots(config, rigs, len(actors), rng)
    n_frames = shots[-1].first_frame + shots[-1].n_frames
    times = np.arange(n_frames) / config.fps
    blur = config.motion_blur
    shutter = 0.5 / config.fps  # 180-degree shutter
    sub_times = (times[:, None] + (np.linspace(-0.5, 0.5, blur) * shutter if blur > 1 else np.zeros(1))).ravel()
    plan = plan_actors(scene, actors, np.maximum(sub_times, 0.0), rng)
    t = lap("cast_and_plan", started)

    # pose everyone at every (sub-)frame: heads first (the gaze targets), then the bodies looking at them
    posed: list[list[PosedActor]] = []
    for row in plan:
        # whom to look at: where their heads were a moment before (the first frame: heads looking ahead)
        before = posed[-1] if posed else [_pose_actor(cast, scene, at, a, None) for at, a in zip(row, actors)]
        heads = {a.name: r.head for a, r in zip(actors, before)}
        posed.append([_pose_actor(cast, scene, at, a, _target_point(scene, heads, at))
                      for at, a in zip(row, actors)])
    centre = blur // 2
    chests = np.array([[0.5 * (p.head + p.pelvis) for p in posed[i * blur + centre]] for i in range(n_frames)])
    shots = aim_shots(shots, rigs, chests, config.occlusion, rng)
    t = lap("pose_actors", t)
    gains = 1.0 + rng.uniform(-config.lighting_change, config.lighting_change, len(shots))
    tints = 1.0 + rng.uniform(-config.lighting_change / 3, config.lighting_change / 3, (len(shots), 3))

    manifest, cam_frames, truth_frames, images = [], [], [], []
    for s_idx, shot in enumerate(shots):
        cams = shot_cameras(shot, rigs[shot.rig], chests, config, config.zoom)
        for k, (K, c2w) in enumerate(cams):
            i = shot.first_frame + k
            name = f"{shot.shot_id}_{k:02d}"
            image_name = f"images/{name}.png"
            camera = PinholeCamera(K, c2w, config.width, config.height)
            if k == 0 or rigs[shot.rig].zooms:  # a static rig sees the same set all shot long
                set_render = renderer.render(camera, (), supersample=config.supersample)
                t = lap("render_set", t)
            rgb = np.zeros((config.height, config.width, 3))
            for b in range(blur):
                people = posed[i * blur + b]
                layer = cast_people(camera, [(p.vertices, cast.faces, colours[p.actor.actor_id]) for p in people],
                                    set_render.static_depth, config.supersample)
                rgb += compose(set_render.rgb, layer) / blur
                if b == centre:
                    truth_layer = layer
            rgb = np.clip(rgb * gains[s_idx] * tints[s_idx], 0, 255).astype(np.uint8)
            t = lap("render_people", t)
            _write_png(episode_dir / image_name, rgb)
            images.append(episode_dir / image_name)
            labels_rel = f"labels/{name}.png"
            _write_png(truth_dir / labels_rel, truth_layer.labels)
            depth_rel = None
            if config.write_set_depth:
                depth_rel = f"depth/{name}.npy"
                (truth_dir / "depth").mkdir(parents=True, exist_ok=True)
                np.save(truth_dir / depth_rel, set_render.static_depth)
            row, people = plan[i * blur + centre], posed[i * blur + centre]
            heads = {p.actor.name: p.head for p in people}
            truth_people = []
            for p_idx, (at, p) in enumerate(zip(row, people)):
                target = _gaze_target(p, _target_point(scene, heads, at), at)
                action = "seated" if at.seated else ("walking" if at.walk_phase is not None else "standing")
                person = _truth_person(p, camera, truth_layer, p_idx, set_render.static_depth, target, action)
                if person is not None:
                    truth_people.append(person)
            t = lap("write_frames_and_truth", t)
            time_s = round(float(times[i]), 6)
            manifest.append(ManifestFrame(image=image_name, shot=shot.shot_id, time_s=time_s))
            cam_frames.append(CameraFrame(image_name=image_name, width=config.width, height=config.height,
                                          intrinsics=K.tolist(), camtoworld=c2w.tolist(), registered=True,
                                          shot=shot.shot_id, time_s=time_s))
            truth_frames.append(TruthFrame(image_name=image_name, index=i, shot=shot.shot_id,
                                           rig=rigs[shot.rig].name, time_s=time_s, set_depth=depth_rel,
                                           labels=labels_rel, people=truth_people))
            if progress:
                print(f"\rrendered {i + 1}/{n_frames} frames", end="", flush=True)
    if progress:
        print()
    episode_dir.mkdir(parents=True, exist_ok=True)
    (episode_dir / "episode.json").write_text(EpisodeManifest(frames=manifest).model_dump_json(indent=1))
    video = None
    t = time.perf_counter()
    if config.write_video:
        video = out_dir / "video" / "episode.mp4"
        _write_video(video, images, config.fps, (config.width, config.height))
        t = lap("write_video", t)
    cameras = CamerasFile(frames=cam_frames)
    truth_dir.mkdir(parents=True, exist_ok=True)
    (truth_dir / "cameras.json").write_text(cameras.to_json())
    names = [f.image_name for f in truth_frames]
    truth = SyntheticTruth(
        fps=config.fps, width=config.width, height=config.height, joint_names=list(skeleton.JOINT_NAMES),
        pose_bones=list(ANNY_POSE_BONES), shape_names=list(ANNY_SHAPE_NAMES), config=config.model_dump(mode="json"),
        set=scene, objects=[TruthObject(name=n, centre=object_point(scene, n).tolist()) for n in GAZE_OBJECTS],
        actors=[TruthActor(actor_id=a.actor_id, name=a.name, phenotype=a.phenotype.tolist(), height_m=a.height_m,
                           colours={k: list(v) for k, v in a.colours.items()}, seated=a.seated) for a in actors],
        cameras=cameras,
        shots=[TruthShot(shot=s.shot_id, rig=rigs[s.rig].name, first_frame=names[s.first_frame],
                         last_frame=names[s.first_frame + s.n_frames - 1], frames=s.n_frames,
                         subject=None if s.subject is None else actors[s.subject].name) for s in shots],
        shot_changes=[ShotChangeFrames(frame_a=names[b.first_frame - 1], frame_b=names[b.first_frame],
                                       shot_a=a.shot_id, shot_b=b.shot_id) for a, b in zip(shots, shots[1:])],
        frames=truth_frames, video=None if video is None else "../video/episode.mp4")
    truth_path = truth_dir / "truth.json"
    truth_path.write_text(truth.to_json())
    lap("write_frames_and_truth", t)
    return SitcomEpisode(root=out_dir, episode_dir=episode_dir, video=video, truth_path=truth_path, truth=truth,
                         seconds=time.perf_counter() - started, timings=timings)


def generate_season(out_dir: Path, config: SitcomSeasonConfig | None = None, body: AnnyBody | None = None,
                    progress: bool = False) -> list[SitcomEpisode]:
    """`n_episodes` episodes of one set (episode k: seed + k, the set from the first episode's seed)."""
    config = config or SitcomSeasonConfig()
    body = body if body is not None else AnnyBody()
    base = config.episode
    set_seed = base.set_seed if base.set_seed is not None else base.seed
    return [generate_sitcom_episode(Path(out_dir) / f"episode_{k:03d}",
                                    base.model_copy(update={"seed": base.seed + k, "set_seed": set_seed}), body,
                                    progress)
            for k in range(config.n_episodes)]


def load_truth(path: Path) -> SyntheticTruth:
    return SyntheticTruth.model_validate_json(Path(path).read_text())
