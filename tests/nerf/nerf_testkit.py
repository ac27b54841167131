"""Test kit for the NeRF tests. A tiny analytic scene: coloured boxes inside a room with coloured walls, seen by a ring of cameras."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.contracts.cameras import CameraFrame, CamerasFile
from services.nerf.data import RayDataset
from services.nerf.encodings import HashGridConfig
from services.nerf.fields import FieldConfig
from services.nerf.models import HashModelConfig
from services.nerf.occupancy import OccupancyConfig
from services.nerf.scene_box import SceneBox
from services.nerf.trainer import TrainerConfig
from shared.geometry.conventions import look_at as geometry_look_at

# The scene lives off the origin and at a scale other than 1, so normalisation is exercised.
WORLD_CENTER = np.array([2.0, -1.0, 3.0])
WORLD_SCALE = 2.5

# A three-walled "set" (floor, back and side walls; y is down, so the floor is at y = +1) with
# furniture boxes, filmed from the open front like a sitcom stage.
WALLS = [  # (min, max, colour)
    (np.array([-1.5, 1.0, -1.0]), np.array([1.5, 1.1, 1.5]), np.array([0.6, 0.45, 0.3])),  # floor
    (np.array([-1.5, -1.2, 1.5]), np.array([1.5, 1.1, 1.6]), np.array([0.9, 0.85, 0.6])),  # back
    (np.array([-1.6, -1.2, -1.0]), np.array([-1.5, 1.1, 1.6]), np.array([0.55, 0.7, 0.8])),  # left
    (np.array([1.5, -1.2, -1.0]), np.array([1.6, 1.1, 1.6]), np.array([0.75, 0.6, 0.8])),  # right
]
OBJECTS = [
    (np.array([-1.0, 0.4, 0.6]), np.array([0.2, 1.0, 1.3]), np.array([0.9, 0.2, 0.2])),  # sofa
    (np.array([0.3, 0.6, -0.2]), np.array([0.9, 1.0, 0.4]), np.array([0.2, 0.8, 0.3])),  # table
    (np.array([-0.4, -0.3, 0.9]), np.array([0.1, 0.4, 1.4]), np.array([0.2, 0.3, 0.9])),  # cabinet
]
LIGHT = np.array([0.3, -0.8, -0.5]) / np.linalg.norm([0.3, -0.8, -0.5])


def _ray_box(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    return tmin.max(-1), tmax.min(-1), np.argmax(tmin, axis=-1)


def shade(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour and hit distance of rays (scene units); rays that miss the set see black."""
    n = o.shape[0]
    best_t = np.full(n, np.inf)
    color = np.zeros((n, 3))
    for k, (lo, hi, c) in enumerate(WALLS + OBJECTS):
        tn, tf, axis = _ray_box(o, d, lo, hi)
        hit = (tf > tn) & (tn > 1e-4) & (tn < best_t)
        lit = 0.55 + 0.45 * np.abs(np.eye(3)[axis] @ LIGHT)
        shaded = c * lit[:, None]
        if k < len(WALLS):  # stripes: some texture on the walls
            p = o + d * tn[:, None]
            shaded = shaded * (0.85 + 0.15 * np.sign(np.sin(4.0 * p.sum(-1))))[:, None]
        color[hit] = shaded[hit]
        best_t[hit] = tn[hit]
    return np.clip(color, 0.0, 1.0), best_t


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """OpenCV camtoworld in this scene's world, whose up is -y."""
    return geometry_look_at(eye, target, up=np.array([0.0, -1.0, 0.0]))


@dataclass
class SyntheticScene:
    cameras: CamerasFile
    images: dict[str, np.ndarray]  # uint8 RGB
    depths: dict[str, np.ndarray]  # world units along the ray
    points: np.ndarray  # "SfM" points, world units
    train_names: list[str]
    heldout_names: list[str]


def to_world(p: np.ndarray) -> np.ndarray:
    return p * WORLD_SCALE + WORLD_CENTER


def render_view(c2w_scene: np.ndarray, K: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:size, 0:size].astype(float) + 0.5  # pixel centres, as COLMAP and cameras.json
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)
    d = pix @ np.linalg.inv(K).T @ c2w_scene[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(c2w_scene[:3, 3], d.shape)
    rgb, t = shade(o, d)
    return (rgb.reshape(size, size, 3) * 255 + 0.5).astype(np.uint8), t.reshape(size, size)


def make_scene(num_train: int = 8, size: int = 40, seed: int = 0) -> SyntheticScene:
    rng = np.random.default_rng(seed)
    focal = 0.9 * size
    K = np.array([[focal, 0, size / 2], [0, focal, size / 2], [0, 0, 1.0]])
    frames, images, depths = [], {}, {}
    train, held = [], []
    n_total = num_train + 2
    heldout = {2, n_total - 3}
    for i in range(n_total):
        a = np.deg2rad(-40.0 + 80.0 * i / (n_total - 1))
        eye = np.array([3.2 * np.sin(a), -0.4 + 0.25 * np.cos(5 * a), -3.2 * np.cos(a) + 0.4])
        c2w_scene = look_at(eye, np.array([0.0, 0.4, 0.5]))
        rgb, t = render_view(c2w_scene, K, size)
        c2w = c2w_scene.copy()
        c2w[:3, 3] = to_world(c2w_scene[:3, 3])
        name = f"frame_{i:03d}.png"
        frames.append(
            CameraFrame(
                image_name=name, width=size, height=size, intrinsics=K.tolist(), camtoworld=c2w.tolist(), registered=True
            )
        )
        images[name] = rgb
        depths[name] = t * WORLD_SCALE
        (held if i in heldout else train).append(name)
    surf = np.concatenate([rng.uniform(lo, hi, (150, 3)) for lo, hi, _ in WALLS + OBJECTS])
    outliers = rng.normal(0, 30, (4, 3))
    points = to_world(np.concatenate([surf, outliers]))
    return SyntheticScene(CamerasFile(frames=frames), images, depths, points, train, held)


def dataset_of(scene: SyntheticScene, names: list[str], box: SceneBox, masks=None) -> RayDataset:
    frames = scene.cameras.by_name()
    return RayDataset(
        [scene.images[n] for n in names],
        np.stack([frames[n].K() for n in names]),
        np.stack([frames[n].c2w() for n in names]),
        names,
        box,
        masks,
    )


def small_trainer_config(**overrides) -> TrainerConfig:
    """A model small enough to learn the synthetic set in seconds on one CPU thread."""
    model = HashModelConfig(
        field=FieldConfig(
            hash_grid=HashGridConfig(num_levels=8, log2_table_size=14, base_resolution=8, max_resolution=128),
            density_hidden=32,
            color_hidden=32,
            appearance_dim=4,
        ),
        occupancy=OccupancyConfig(resolution=32, warmup_steps=64, update_every=8),
        steps_per_diagonal=128,
        train_background="black",
        transient_start_step=100,
    )
    base = dict(model=model, max_steps=300, batch_rays=256, lr=2e-2, eval_interval=100, checkpoint_interval=100, seed=0,
                threads=1)
    base.update(overrides)
    return TrainerConfig(**base)
