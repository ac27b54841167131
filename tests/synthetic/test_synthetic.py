"""The synthetic episode generator: determinism, contracts, camera/render consistency, masks, geometry."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import EpisodeManifest
from shared.geometry.conventions import look_at
from shared.synthetic import (Box, PersonPose, PersonShape, PinholeCamera, SceneRenderer, StaticScene,
                              SyntheticEpisode, SyntheticEpisodeConfig, generate_episode, load_scene_file,
                              load_static_scene)


SMALL = SyntheticEpisodeConfig(seed=3, width=320, height=240, n_shots=3, frames_per_shot=2, texels_per_m=128)


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> SyntheticEpisode:
    return generate_episode(tmp_path_factory.mktemp("ep"), SMALL)


def _read(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, path
    return image[..., ::-1] if image.ndim == 3 else image


def test_layout_and_contracts(episode: SyntheticEpisode) -> None:
    root = episode.root
    manifest = EpisodeManifest.model_validate_json((root / "episode.json").read_text())
    cameras = CamerasFile.model_validate_json((root / "ground_truth" / "cameras.json").read_text())
    assert json.loads((root / "ground_truth" / "cameras.json").read_text())["schema"] == "sitcoms3d.cameras/v1"
    n = SMALL.n_shots * SMALL.frames_per_shot
    assert len(manifest.frames) == len(cameras.frames) == len(cameras.registered()) == n
    times = [f.time_s for f in manifest.frames]
    assert all(b > a for a, b in zip(times, times[1:]))
    shots = [f.shot for f in manifest.frames]
    assert len(set(shots)) == SMALL.n_shots
    for mf, cf in zip(manifest.frames, cameras.frames):
        assert (root / mf.image).is_file() and (root / mf.mask).is_file()
        assert mf.image.startswith("images/") and mf.mask.startswith("masks/")
        assert Path(cf.image_name).name == Path(mf.image).name
        assert (cf.shot, cf.time_s) == (mf.shot, mf.time_s)
        assert _read(root / mf.image).shape == (SMALL.height, SMALL.width, 3)
        K, c2w = cf.K(), cf.c2w()
        assert K[0, 0] == K[1, 1] and 0.7 * SMALL.width * 0.9 < K[0, 0] < 1.6 * SMALL.width * 1.1
        assert (K[0, 2], K[1, 2]) == (SMALL.width / 2, SMALL.height / 2)
        R = c2w[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # camera y points down in an upright world (z up): y's world z component is negative
        assert R[2, 1] < -0.8
        assert 1.1 < c2w[2, 3] < 1.9
    # within a shot the camera moves a little; shots are set up far apart
    centres = {f.shot: [] for f in cameras.frames}
    for f in cameras.frames:
        centres[f.shot].append(f.c2w()[:3, 3])
    per_shot = [np.array(c) for c in centres.values()]
    assert all(0.0 < np.linalg.norm(c[0] - c[-1]) < 0.3 for c in per_shot)
    assert min(np.linalg.norm(a[0] - b[0]) for i, a in enumerate(per_shot) for b in per_shot[i + 1:]) > 0.5


def test_deterministic_for_a_seed(episode: SyntheticEpisode, tmp_path: Path) -> None:
    again = generate_episode(tmp_path / "again", SMALL)
    for a, b in zip(episode.images + episode.masks, again.images + again.masks):
        assert a.read_bytes() == b.read_bytes()
    assert episode.cameras_path.read_text() == again.cameras_path.read_text()
    assert episode.scene_path.read_text() == again.scene_path.read_text()
    other = generate_episode(tmp_path / "other", SMALL.model_copy(update={"seed": 4, "n_shots": 1}))
    assert other.images[0].read_bytes() != episode.images[0].read_bytes()
    assert other.cameras.frames[0].camtoworld != episode.cameras.frames[0].camtoworld


def test_rendered_depth_matches_ground_truth_cameras(episode: SyntheticEpisode) -> None:
    scene = load_static_scene(episode.scene_path)
    points = scene.sample_surface(4000, np.random.default_rng(0))
    cameras = CamerasFile.model_validate_json(episode.cameras_path.read_text())
    for frame, depth_path, mask_path in zip(cameras.frames, episode.depths, episode.masks):
        depth = np.load(depth_path)
        mask = _read(mask_path) > 0
        # project with K and the inverse of camtoworld, independently of the renderer's code
        cam = (np.c_[points, np.ones(len(points))] @ frame.w2c().T)[:, :3]
        uvw = cam @ frame.K().T
        z = cam[:, 2]
        in_front = z > 0.1
        uv = uvw[in_front, :2] / uvw[in_front, 2:]
        z = z[in_front]
        # inverse depth is affine in pixel coordinates on a plane: interpolating it between the four
        # nearest pixel centres gives the exact depth at the point's projection away from edges
        x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
        inside = (x >= 0) & (x < frame.width - 1) & (y >= 0) & (y < frame.height - 1)
        x, y, z = x[inside], y[inside], z[inside]
        c0, r0 = np.floor(x).astype(int), np.floor(y).astype(int)
        fx, fy = x - c0, y - r0
        inv = 1.0 / depth.astype(float)
        inv_at = ((1 - fy) * ((1 - fx) * inv[r0, c0] + fx * inv[r0, c0 + 1])
                  + fy * ((1 - fx) * inv[r0 + 1, c0] + fx * inv[r0 + 1, c0 + 1]))
        rendered = 1.0 / inv_at
        visible = ~mask[np.rint(y).astype(int), np.rint(x).astype(int)]
        assert visible.sum() > 200
        # a point is either what the pixel sees (same depth) or hidden behind it (deeper); a sampled
        # point in front of the rendered surface would mean the cameras and the renders disagree
        # (a third or so of the samples are hidden: back faces of furniture, floor behind the sofa)
        matches = np.abs(rendered - z) < 1e-3 * z
        assert matches[visible].mean() > 0.45, frame.image_name
        nearest = np.min([depth[r0, c0], depth[r0, c0 + 1], depth[r0 + 1, c0], depth[r0 + 1, c0 + 1]], axis=0)
        assert (nearest[visible] > z[visible] * 1.03).mean() < 0.005, frame.image_name


def test_depth_is_exact_on_a_plane() -> None:
    scene = StaticScene(room=Box(name="room", min=(0, 0, 0), max=(6, 5, 3)), texels_per_m=64)
    renderer = SceneRenderer(scene)
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    # rolled, so the floor's depth changes along rows and columns (catches half-pixel convention slips)
    c2w = look_at(np.array([3.0, 2.5, 1.5]), np.array([3.5, 4.0, 0.0]), roll=0.4)
    result = renderer.render(PinholeCamera(K, c2w, 80, 60), supersample=2)
    u, v = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ c2w[:3, :3].T
    t_floor = -1.5 / rays[..., 2]  # rays have camera z = 1, so t is the depth
    floor = (rays[..., 2] < 0) & (t_floor * rays[..., 1] + 2.5 < 4.9)  # rays that land on the floor
    floor &= np.abs(t_floor * rays[..., 0] + 3.0 - 3.0) < 2.9
    assert floor.sum() > 1000
    np.testing.assert_allclose(result.static_depth[floor], t_floor[floor], rtol=1e-4)
    assert not result.occluder_mask.any()


def test_masks_cover_the_people_and_only_them(episode: SyntheticEpisode) -> None:
    scene_file = load_scene_file(episode.scene_path)
    renderer = SceneRenderer(scene_file.static)
    cameras = episode.cameras.frames
    lo, hi = SMALL.occluder_coverage
    for occ, mask_path in zip(scene_file.frames, episode.masks):
        mask = _read(mask_path)
        assert set(np.unique(mask)) <= {0, 255}
        assert lo <= (mask > 0).mean() <= hi, (occ.image_name, (mask > 0).mean())
        assert occ.coverage == pytest.approx((mask > 0).mean())
    # re-render two frames from the recorded placements: same pixels; the set alone differs only in the mask
    for i in (0, len(cameras) - 1):
        cam = PinholeCamera.from_frame(cameras[i])
        people = scene_file.frames[i].people
        assert Path(cameras[i].image_name).name == Path(scene_file.frames[i].image_name).name
        image, mask = _read(episode.images[i]), _read(episode.masks[i]) > 0
        full = renderer.render(cam, people, supersample=SMALL.supersample)
        assert np.array_equal(full.rgb, image)
        assert np.array_equal(full.occluder_mask, mask)
        assert np.all(full.depth[mask] < full.static_depth[mask])
        static = renderer.render(cam, [], supersample=SMALL.supersample)
        assert np.array_equal(static.rgb[~mask], image[~mask])
        changed = np.abs(static.rgb.astype(int) - image.astype(int)).max(axis=-1) > 0
        assert changed[mask].mean() > 0.9


def test_people_move_and_are_person_sized(episode: SyntheticEpisode) -> None:
    frames = load_scene_file(episode.scene_path).frames
    assert all(len(f.people) == SMALL.n_occluders for f in frames)
    for a, b in zip(frames, frames[1:]):
        if a.shot == b.shot:
            for p, q in zip(a.people, b.people):
                assert np.hypot(p.x - q.x, p.y - q.y) >= SMALL.walk_step_m[0] - 1e-9
    assert all(1.6 <= p.shape.height <= 1.9 for f in frames for p in f.people)


def test_person_hidden_behind_furniture_leaves_no_mask() -> None:
    wardrobe = Box(name="wardrobe", min=(2.0, 3.0, 0.0), max=(4.0, 3.6, 2.3))
    scene = StaticScene(room=Box(name="room", min=(0, 0, 0), max=(6, 6, 2.6)), furniture=[wardrobe],
                        texels_per_m=64)
    renderer = SceneRenderer(scene)
    K = np.array([[60.0, 0, 48], [0, 60.0, 36], [0, 0, 1]])
    cam = PinholeCamera(K, look_at(np.array([3.0, 0.3, 1.0]), np.array([3.0, 4.0, 1.0])), 96, 72)
    shape = PersonShape.from_height(1.8)
    behind = renderer.render(cam, [PersonPose(person_id=0, x=3.0, y=4.3, shape=shape)])
    assert not behind.occluder_mask.any()
    in_front = renderer.render(cam, [PersonPose(person_id=0, x=3.0, y=2.3, shape=shape)])
    assert 0.05 < in_front.occluder_mask.mean() < 0.5
    assert np.all(in_front.depth[in_front.occluder_mask] < in_front.static_depth[in_front.occluder_mask])
    # the person stands on the floor and is about 1.8 m tall: the silhouette's rows span that height
    rows = np.flatnonzero(in_front.occluder_mask.any(axis=1))
    top, bottom = rows.min(), rows.max() + 1
    c2w = cam.camtoworld
    z_depth = ((np.array([3.0, 2.3, 0.9]) - c2w[:3, 3]) @ c2w[:3, :3])[2]
    assert (bottom - top) * z_depth / K[1, 1] == pytest.approx(1.8, rel=0.1)


def _box_scene() -> StaticScene:
    return StaticScene(room=Box(name="room", min=(0, 0, 0), max=(4, 3, 2.5)),
                       furniture=[Box(name="table", min=(1, 1, 0), max=(2, 2, 1))])


def test_surface_distance_by_hand() -> None:
    scene = _box_scene()
    points = np.array([
        [0.5, 0.5, 1.0],  # 0.5 from the walls x=0 and y=0
        [1.5, 1.5, 1.5],  # 0.5 above the table top
        [1.2, 1.5, 0.5],  # inside the table, 0.2 from its face x=1
        [3.0, 2.0, 1.2],  # 1.0 from wall x=4 and y=3, 1.2 from the floor, 1.3 from the ceiling
        [5.0, 1.5, 1.25],  # outside the room, 1.0 beyond wall x=4
        [2.0, 1.5, 0.5],  # on the table's face
        [2.5, 2.5, 1.5],  # 0.5 from wall y=3; table corner edge at distance sqrt(0.25+0.25+0.25)
    ])
    expected = [0.5, 0.5, 0.2, 1.0, 1.0, 0.0, 0.5]
    np.testing.assert_allclose(scene.surface_distance(points), expected, atol=1e-12)
    # nearest to the table's top corner edge point (2, 2, 1)
    assert scene.surface_distance(np.array([[2.2, 2.2, 1.2]]))[0] == pytest.approx(np.sqrt(3 * 0.04))
    np.testing.assert_array_equal(scene.is_occupied(points), [False, False, True, False, True, False, False])


def test_surface_samples_lie_on_exposed_surfaces() -> None:
    scene = _box_scene()
    points, normals = scene.sample_surface_with_normals(3000, np.random.default_rng(1))
    assert points.shape == (3000, 3)
    np.testing.assert_allclose(scene.surface_distance(points), 0.0, atol=1e-12)
    assert not scene.is_occupied(points + 1e-3 * normals).any()
    # nothing from the floor under the table or the table's buried bottom face
    under = (points[:, 2] == 0) & np.all((points[:, :2] > 1) & (points[:, :2] < 2), axis=1)
    assert not under.any()
    # roughly uniform by area: the table top (1 m^2) against the floor (12 - 1 m^2)
    top = np.isclose(points[:, 2], 1.0) & np.all((points[:, :2] >= 1) & (points[:, :2] <= 2), axis=1)
    floor = points[:, 2] == 0
    assert top.sum() / floor.sum() == pytest.approx(1 / 11, rel=0.3)


def test_scene_json_round_trip(episode: SyntheticEpisode) -> None:
    assert load_static_scene(episode.scene_path) == episode.scene
    raw = json.loads(episode.scene_path.read_text())
    assert raw["schema"] == "sitcoms3d.synthetic_scene/v1" and raw["units"] == "m"
    assert len(raw["frames"]) == len(episode.images)
