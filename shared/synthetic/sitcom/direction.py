"""Blocking and camera direction: where each actor is, what they do and look at, over the episode's
timeline, and which recurring camera films each shot.

Time runs continuously across cuts (as on a multi-camera sitcom: a cut changes the camera, not the moment).
Camera rigs stand on the open side of the set (low y, the sofa against the far wall faces them); a shot's
rig keeps its position and focal across the episode and aims at the shot's subject (the master: at the
group). One rig zooms within its shots."""

from __future__ import annotations

import dataclasses

import numpy as np

from shared.geometry.conventions import look_at
from shared.synthetic.scene import StaticScene
from shared.synthetic.sitcom.cast import Actor, yaw_towards
from shared.synthetic.sitcom.config import SitcomEpisodeConfig

GAZE_OBJECTS = ("picture", "lamp", "shelf", "table_top", "cabinet")
RIG_NAMES = ("master", "left", "right", "close", "side")
WALK_SPEED_M_S = 0.8
STRIDE_M = 1.3  # one walking cycle (two steps)
CHEAT_OUT = 0.8  # weight of the cameras' direction (-y) in a standing actor's facing


@dataclasses.dataclass(frozen=True)
class CameraRig:
    name: str
    position: np.ndarray
    focal_px: float
    zooms: bool


@dataclasses.dataclass(frozen=True)
class ShotPlan:
    shot_id: str
    rig: int
    first_frame: int
    n_frames: int
    subject: int | None  # actor id the camera aims at; None: the master's wide view of everyone


@dataclasses.dataclass(frozen=True)
class ActorAt:
    """What one actor does at one instant (before posing)."""

    position: np.ndarray  # floor (x, y) of the root
    yaw: float
    walk_phase: float | None  # radians; None when not walking
    seated: bool
    target_kind: str  # "person" | "object"
    target_name: str  # actor name or furniture name


def furniture(scene: StaticScene, name: str):
    return next(b for b in scene.furniture if b.name == name)


def object_point(scene: StaticScene, name: str) -> np.ndarray:
    box = furniture(scene, name)
    return (box.lo() + box.hi()) / 2


def seat_height(scene: StaticScene) -> float:
    return float(furniture(scene, "sofa_seat").hi()[2])


def make_rigs(scene: StaticScene, config: SitcomEpisodeConfig, rng: np.random.Generator) -> list[CameraRig]:
    w = scene.room.hi()[0]
    jitter = lambda s: rng.uniform(-s, s)  # noqa: E731
    spots = [(w / 2 + jitter(0.2), 0.35, 1.55), (0.27 * w + jitter(0.2), 0.8, 1.45),
             (0.73 * w + jitter(0.2), 0.8, 1.45), (w / 2 + 0.5 + jitter(0.2), 1.0, 1.35), (0.45, 2.4, 1.6)]
    lo, hi = config.focal_range
    n = config.n_cameras
    focal = [lo] + list(np.linspace((lo + hi) / 2, hi, n - 1)) if n > 1 else [lo]
    zoom_rig = 3 if n > 3 else n - 1
    return [CameraRig(RIG_NAMES[i], np.array(spots[i]) + np.r_[0, 0, jitter(0.1)],
                      float(focal[i] * config.width * rng.uniform(0.95, 1.05)), zooms=i == zoom_rig and config.zoom > 0)
            for i in range(n)]


def _floor_zone(scene: StaticScene) -> tuple[np.ndarray, np.ndarray]:
    table = furniture(scene, "table_top")
    lo = np.array([scene.room.lo()[0] + 0.8, 1.6])
    hi = np.array([scene.room.hi()[0] - 0.8, table.lo()[1] - 0.4])
    return lo, hi


def _walker_path(scene: StaticScene, zone: tuple[np.ndarray, np.ndarray], times: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Floor positions [N,2] and walking flags [N] for one actor: stand, walk to a waypoint, stand, ..."""
    lo, hi = zone

    def waypoint() -> np.ndarray:
        for _ in range(200):
            p = rng.uniform(lo, hi)
            if scene.free_floor(p[None], 0.4)[0]:
                return p
        raise RuntimeError("no free floor in the actors' zone")

    pos, walking = np.zeros((len(times), 2)), np.zeros(len(times), bool)
    here, t, i = waypoint(), 0.0, 0
    while i < len(times):
        stand_until = t + rng.uniform(1.0, 3.5)
        while i < len(times) and times[i] < stand_until:
            pos[i] = here
            i += 1
        there = waypoint()
        dist = float(np.linalg.norm(there - here))
        t0, t1 = stand_until, stand_until + dist / WALK_SPEED_M_S
        while i < len(times) and times[i] < t1:
            pos[i] = here + (there - here) * (times[i] - t0) / (t1 - t0)
            walking[i] = True
            i += 1
        here, t = there, t1
    return pos, walking


def plan_actors(scene: StaticScene, actors: list[Actor], times: np.ndarray,
                rng: np.random.Generator) -> list[list[ActorAt]]:
    """Per frame, per actor, what they do. Walkers keep to their own strip of floor (no collisions)."""
    seat = furniture(scene, "sofa_seat")
    zone_lo, zone_hi = _floor_zone(scene)
    walkers = [a for a in actors if not a.seated]
    edges = np.linspace(zone_lo[0], zone_hi[0], len(walkers) + 1)
    positions, walking = {}, {}
    for k, a in enumerate(walkers):
        strip = (np.array([edges[k] + 0.2, zone_lo[1]]), np.array([edges[k + 1] - 0.2, zone_hi[1]]))
        positions[a.actor_id], walking[a.actor_id] = _walker_path(scene, strip, times, rng)
    for a in actors:
        if a.seated:
            x = rng.uniform(seat.lo()[0] + 0.35, seat.hi()[0] - 0.35)
            positions[a.actor_id] = np.tile([x, seat.hi()[1] - 0.33], (len(times), 1))
            walking[a.actor_id] = np.zeros(len(times), bool)
    # gaze targets change every 1-3 s: mostly another actor, sometimes an object of the set
    targets = {}
    for a in actors:
        seq, t_next, current = [], -1.0, None
        for t in times:
            if t >= t_next:
                others = [b.name for b in actors if b.actor_id != a.actor_id]
                current = (("person", str(rng.choice(others))) if rng.random() < 0.75
                           else ("object", str(rng.choice(GAZE_OBJECTS))))
                t_next = t + rng.uniform(1.0, 3.0)
            seq.append(current)
        targets[a.actor_id] = seq
    plan = []
    for i, t in enumerate(times):
        row = []
        for a in actors:
            p = positions[a.actor_id][i]
            if a.seated:
                yaw = 0.0  # the sofa faces -y
            elif walking[a.actor_id][i]:
                j = min(i + 1, len(times) - 1)
                step = positions[a.actor_id][j] - positions[a.actor_id][max(i - 1, 0)]
                yaw = yaw_towards(np.r_[step, 0.0]) if np.linalg.norm(step) > 1e-6 else 0.0
            else:  # face the others, opened towards the cameras' side as actors "cheat out" on a set
                centre = np.mean([positions[b.actor_id][i] for b in actors if b.actor_id != a.actor_id], axis=0)
                towards = (centre - p) / max(np.linalg.norm(centre - p), 1e-6)
                yaw = yaw_towards(np.r_[towards + CHEAT_OUT * np.array([0.0, -1.0]), 0.0])
            travelled = np.sum(np.linalg.norm(np.diff(positions[a.actor_id][: i + 1], axis=0), axis=1))
            phase = 2 * np.pi * travelled / STRIDE_M if walking[a.actor_id][i] else None
            kind, name = targets[a.actor_id][i]
            row.append(ActorAt(position=p, yaw=yaw, walk_phase=phase, seated=a.seated, target_kind=kind,
                               target_name=name))
        plan.append(row)
    return plan


def plan_shots(config: SitcomEpisodeConfig, rigs: list[CameraRig], n_actors: int,
               rng: np.random.Generator) -> list[ShotPlan]:
    """Shot lengths in [shot_seconds]; a master first and about every fourth shot, shot / reverse shot between
    the left and right rigs, the other rigs now and then; never the same rig twice in a row."""
    shots, first = [], 0
    prev = None
    for k in range(config.n_shots):
        n_frames = max(1, int(round(rng.uniform(*config.shot_seconds) * config.fps)))
        if k == 0 or (k % 4 == 0 and prev != 0):
            rig = 0
        elif prev in (1, 2) and len(rigs) > 2 and rng.random() < 0.7:
            rig = 3 - prev  # the reverse shot
        else:
            rig = int(rng.choice([r for r in range(len(rigs)) if r != prev]))
        subject = None if rig == 0 else int(rng.integers(n_actors))
        shots.append(ShotPlan(f"shot{k:03d}", rig, first, n_frames, subject))
        first += n_frames
        prev = rig
    return shots


def aim_shots(shots: list[ShotPlan], rigs: list[CameraRig], chests: np.ndarray, occlusion: float,
              rng: np.random.Generator) -> list[ShotPlan]:
    """Fix each shot's subject: with probability `occlusion`, the actor another actor stands most in front
    of from that rig (a partly hidden person); `chests` [N frames, actors, 3]."""
    out = []
    for shot in shots:
        if shot.subject is None:
            out.append(shot)
            continue
        mid = chests[shot.first_frame + shot.n_frames // 2]
        cam = rigs[shot.rig].position
        subject = shot.subject
        if rng.random() < occlusion:
            def blocking(p: int) -> float:
                ray = (mid[p] - cam) / np.linalg.norm(mid[p] - cam)
                gaps = [np.linalg.norm(np.cross(mid[q] - cam, ray)) for q in range(len(mid))
                        if q != p and (mid[q] - cam) @ ray < (mid[p] - cam) @ ray]
                return min(gaps, default=np.inf)
            subject = int(np.argmin([blocking(p) for p in range(len(mid))]))
        out.append(dataclasses.replace(shot, subject=subject))
    return out


def shot_cameras(shot: ShotPlan, rig: CameraRig, chests: np.ndarray, config: SitcomEpisodeConfig,
                 zoom: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(K, camtoworld) per frame of the shot: a static rig aimed at the subject's mean chest over the shot
    (the master: at the group's centre); the zooming rig's focal grows by `zoom` over the shot."""
    span = chests[shot.first_frame: shot.first_frame + shot.n_frames]
    # the master frames the group; the other rigs the subject's upper body (a little above the chest)
    target = span.reshape(-1, 3).mean(0) if shot.subject is None else span[:, shot.subject].mean(0) + [0, 0, 0.15]
    c2w = look_at(rig.position, target)
    out = []
    for k in range(shot.n_frames):
        f = rig.focal_px * (1.0 + (zoom * k / max(shot.n_frames - 1, 1) if rig.zooms else 0.0))
        K = np.array([[f, 0.0, config.width / 2], [0.0, f, config.height / 2], [0.0, 0.0, 1.0]])
        out.append((K, c2w))
    return out


__all__ = ["ActorAt", "CameraRig", "GAZE_OBJECTS", "ShotPlan", "aim_shots", "make_rigs",
           "object_point", "plan_actors", "plan_shots", "seat_height", "shot_cameras"]
