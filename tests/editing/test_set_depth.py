"""The set's depth behind a removed person where the NeRF has none, with known answers: a floor and a wall seen by
one camera, and a textured wall that another viewpoint sees behind the person."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from services.editing.layers import people_depths
from services.editing.removal import SourceView, remove_person
from services.editing.set_depth import complete_depth, window_rays
from services.nerf.export import CameraRender
from shared.contracts.editing import RemovalFill
from shared.synthetic.render import PinholeCamera

W, H = 160, 120
K = np.array([[150.0, 0, W / 2], [0, 150.0, H / 2], [0, 0, 1]])
WALL_Z = 6.0  # the wall z = 6 (world = the first camera's axes: y down); the floor y = 1.5
FLOOR_Y = 1.5


def _true_depth(camera: PinholeCamera) -> np.ndarray:
    """z-depth of the wall or the floor, whichever the ray meets first."""
    rays = window_rays(camera, (0, 0, W, H))
    c = camera.centre
    t_wall = (WALL_Z - c[2]) / rays[..., 2]
    with np.errstate(divide="ignore"):
        t_floor = np.where(rays[..., 1] > 1e-9, (FLOOR_Y - c[1]) / rays[..., 1], np.inf)
    t = np.minimum(t_wall, t_floor)
    return t * (rays @ camera.camtoworld[:3, 2])


def _set_points(n: int = 600, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    wall = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, FLOOR_Y, n), np.full(n, WALL_Z)])
    floor = np.column_stack([rng.uniform(-4, 4, n), np.full(n, FLOOR_Y), rng.uniform(1, WALL_Z, n)])
    return np.concatenate([wall, floor])


def test_the_hole_takes_the_depth_of_the_floor_and_wall_around_it():
    camera = PinholeCamera(K, np.eye(4), W, H)
    truth = _true_depth(camera)
    missing = np.zeros((H, W), bool)
    missing[30:110, 50:110] = True  # across the wall and the floor's edge
    nerf = np.where(missing, 0.0, truth).astype(np.float32)
    ring = ~missing
    for points in (None, _set_points()):  # the NeRF's surface around the hole alone, and with the SfM points
        depth = complete_depth(camera, (0, 0, W, H), nerf, missing, ring, points)
        rel = np.abs(depth[missing] / truth[missing] - 1.0)
        assert np.median(rel) < 0.01 and np.mean(rel < 0.03) > 0.9
        assert (depth[~missing] == nerf[~missing]).all()  # the NeRF's own depth is kept
    # the NeRF has no surface anywhere near (the wall outside its box): the SfM points alone give the depth
    depth = complete_depth(camera, (0, 0, W, H), np.zeros((H, W), np.float32), missing, ring, _set_points())
    rel = np.abs(depth[missing] / truth[missing] - 1.0)
    assert np.median(rel) < 0.01 and np.mean(rel < 0.03) > 0.9


def _texture(points: np.ndarray) -> np.ndarray:
    """uint8 colours of wall points: stripes both ways, so that a wrong warp shows."""
    x, y = points[..., 0], points[..., 1]
    r = 128 + 100 * np.sin(7.0 * x)
    g = 128 + 100 * np.sin(5.0 * y + 1.0)
    b = 128 + 60 * np.sin(3.0 * (x + y))
    return np.clip(np.stack([r, g, b], -1), 0, 255).astype(np.uint8)


def _wall_image(camera: PinholeCamera) -> np.ndarray:
    rays = window_rays(camera, (0, 0, W, H))
    t = (WALL_Z - camera.centre[2]) / rays[..., 2]
    return _texture(camera.centre + rays * t[..., None])


def _aside_scene():
    """A person (a box) 3 m in front of the textured wall, and a source 0.8 m aside that sees the wall behind it;
    a NeRF whose box leaves the wall out (no surface anywhere), the wall's SfM points."""
    pytest.importorskip("embreex")
    frame_cam = PinholeCamera(K, np.eye(4), W, H)
    c2w = np.eye(4)
    c2w[0, 3] = 0.8
    source_cam = PinholeCamera(K, c2w, W, H)
    person = trimesh.creation.box(extents=(0.5, 1.4, 0.3))
    person_mesh = (np.asarray(person.vertices) + [0.0, 0.2, 3.0], np.asarray(person.faces, np.int64))
    background = _wall_image(frame_cam)
    on_person = np.isfinite(people_depths(frame_cam, [person_mesh])[..., 0])
    image = background.copy()
    image[on_person] = (255, 0, 0)
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-4, 4, 800), rng.uniform(-3, 3, 800), np.full(800, WALL_Z)])

    def no_surface(K_, c2w_, width, height) -> CameraRender:
        return CameraRender(rgb=np.full((height, width, 3), 90, np.uint8), depth=np.zeros((height, width), np.float32))

    def remove(fill: RemovalFill, source_image: np.ndarray | None = None, source_people: np.ndarray | None = None):
        src_rgb = _wall_image(source_cam) if source_image is None else source_image
        people = np.zeros((H, W), bool) if source_people is None else source_people
        source = SourceView(camera=source_cam, person=lambda: people, image=lambda: src_rgb, same_shot=False)
        return remove_person(image, frame_cam, [person_mesh], 0, no_surface, on_person, dilate_px=2, feather_px=0,
                             sources=[source], fill=fill, set_points=points)

    return background, source_cam, remove


def test_other_frames_fill_a_hole_where_the_nerf_has_no_surface():
    background, _, remove = _aside_scene()
    res = remove(RemovalFill())
    hole = res.mask.hole
    assert hole.sum() > 500
    assert res.from_frames[hole].mean() > 0.95 and not res.inpainted[hole].any()
    err = np.abs(res.image[hole].astype(float) - background[hole].astype(float))
    assert np.median(err) < 4.0
    without = remove(RemovalFill(depth_planes=0))  # no depth: nothing to warp, all inpainted
    assert not without.from_frames[hole].any() and without.inpainted[hole].all()
    assert np.median(np.abs(without.image[hole].astype(float) - background[hole].astype(float))) > 3 * np.median(err)


def test_a_person_the_source_mask_missed_is_kept_out_by_its_detection_box(tmp_path):
    """The source frame shows another person (green) right where the hole's wall is, and its person mask missed
    them; that person's detection box keeps their pixels out of the fill."""
    import cv2

    from services.editing.episode import _source_people
    from shared.contracts import artifacts as keys
    from shared.store.local import LocalStore

    background, source_cam, remove = _aside_scene()
    source = _wall_image(source_cam)
    seen_through = remove(RemovalFill())
    hole = seen_through.mask.hole
    rows, cols = np.nonzero(hole)
    # where the hole's middle lands in the source (the wall at z = 6; the source 0.8 m to the right sees it shifted
    # left)
    shift = K[0, 0] * 0.8 / WALL_Z
    box = (cols.min() - shift + 5, rows.min() + 10, cols.max() - shift - 5, rows.max() - 10)
    x0, y0, x1, y1 = (int(v) for v in box)
    source[y0:y1, x0:x1] = (0, 255, 0)
    unmasked = remove(RemovalFill(), source_image=source)
    green = lambda rgb: (np.abs(rgb.astype(int) - (0, 255, 0)).max(-1) < 40).mean()  # the person's colour
    assert green(background[hole]) == 0.0
    assert green(unmasked.image[hole]) > 0.05  # the mask alone lets them in
    store = LocalStore(tmp_path)  # the source's stored mask is empty: it missed the person
    store.put_bytes(keys.MASKS_PREFIX + "s.png", cv2.imencode(".png", np.zeros((H, W), np.uint8))[1].tobytes())
    people = _source_people(store, "s.png", (H, W), [box], missed_below=0.2)
    boxed = remove(RemovalFill(), source_image=source, source_people=people)
    assert green(boxed.image[hole]) == 0.0


def test_only_the_boxes_of_people_the_source_mask_missed_are_kept_out(tmp_path):
    """A source frame's mask found one fitted person and missed the other: the missed one's box is kept out, the
    found one keeps its (tighter) mask."""
    import cv2

    from services.editing.episode import _source_people
    from shared.contracts import artifacts as keys
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path)
    mask = np.zeros((H, W), np.uint8)
    mask[20:60, 20:40] = 255  # the person found: the mask fills half its box
    store.put_bytes(keys.MASKS_PREFIX + "a.png", cv2.imencode(".png", mask)[1].tobytes())
    found, missed = (10.0, 20.0, 50.0, 60.0), (100.0, 30.0, 130.0, 90.0)
    people = _source_people(store, "a.png", (H, W), [found, missed], missed_below=0.2)
    assert people[35:85, 103:127].all()  # the missed person's box
    assert not people[20:60, 12:18].any()  # beside the found person, inside its box: the mask says free
    assert (people[20:60, 20:40]).all()


def test_the_set_points_are_none_when_absent_and_a_file_that_does_not_read_is_logged(tmp_path, caplog):
    from services.editing.episode import set_points
    from services.sfm.ply import point_ply_bytes
    from shared.contracts import artifacts as keys
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path / "store")
    assert set_points(store) is None and not caplog.records  # no SfM points: nothing to say
    store.put_bytes(keys.SPARSE_POINTS, b"ply\nformat ascii 1.0\nelement vertex 3\n")  # cut before end_header
    with caplog.at_level("WARNING"):
        assert set_points(store) is None
    assert "do not read" in caplog.text
    points = _set_points(5)
    store.put_bytes(keys.SPARSE_POINTS, point_ply_bytes(points))
    np.testing.assert_allclose(set_points(store), points, atol=1e-5)
