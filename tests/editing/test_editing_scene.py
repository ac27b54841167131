"""Edits with known answers on a tiny generated episode: the generator's own set renderer stands in for the NeRF
and the true actors' meshes for the fitted people, so a removal must give back the true background and an
insertion must be hidden exactly where the true set or a true actor is nearer."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from evaluation.episode.editing import (frame_labels, frame_light, frame_set_depth, mask_iou, psnr_inside, seen_elsewhere,
                                        truth_camera, truth_people, truth_set_renderer)
from services.editing.insertion import insert_object
from services.editing.meshes import mesh_from_bytes, posed_object, primitive_mesh
from services.editing.people_render import with_people
from services.editing.removal import remove_person, telea_baseline
from shared.contracts.editing import ObjectPose, PrimitiveObject
from shared.contracts.humans import WorldScale
from shared.errors import InputError
from shared.geometry.glb import glb_bytes, vertex_normals
from tests.editing.episodes import actor_episode

TINY = {"seed": 4, "n_actors": 2, "n_cameras": 2, "n_shots": 2, "shot_seconds": (1.0, 1.0), "fps": 1.0,
        "width": 160, "height": 96, "texels_per_m": 60.0, "write_video": False}


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    ep, body = actor_episode(tmp_path_factory, "edit_sitcom", TINY)
    frame = max(ep.truth.frames, key=lambda f: min(p.visible_pixels for p in f.people))  # both people well seen
    image = cv2.cvtColor(cv2.imread(str(ep.episode_dir / frame.image_name)), cv2.COLOR_BGR2RGB)
    return ep, body, frame, image


def _frame_truth(episode):
    ep, body, frame, image = episode
    truth, truth_dir = ep.truth, ep.truth_path.parent
    camera = truth_camera(truth, frame.image_name)
    labels = frame_labels(truth_dir, frame)
    unlit = truth_set_renderer(truth)(camera.K, camera.camtoworld, camera.width, camera.height).rgb
    render = truth_set_renderer(truth, frame_light(image, unlit, labels == 0))
    return camera, labels, render, truth_people(truth, frame, body)


@pytest.mark.parametrize("target", [0, 1])
def test_a_removed_person_leaves_the_true_background(episode, target):
    image = episode[3]
    camera, labels, render, meshes = _frame_truth(episode)
    background = render(camera.K, camera.camtoworld, camera.width, camera.height).rgb
    assert np.mean(np.abs(background[labels == 0].astype(int) - image[labels == 0])) < 1.0  # the light is right

    result = remove_person(image, camera, meshes, target, render, person_mask=labels > 0, dilate_px=2, feather_px=2)
    hole = result.mask.hole
    person = labels == target + 1
    assert person.sum() > 50 and hole[person].all()  # every pixel the person showed in is filled
    assert psnr_inside(result.image, background, hole) > 35.0
    telea = telea_baseline(image, hole)
    assert psnr_inside(telea, background, hole) < psnr_inside(result.image, background, hole)
    half = remove_person(image, camera, meshes, target, render, person_mask=labels > 0, dilate_px=2, feather_px=2,
                         render_downscale=2.0)  # the fill rendered at half resolution, resized back
    assert np.array_equal(half.mask.hole, hole)
    assert psnr_inside(telea, background, hole) + 3 < psnr_inside(half.image, background, hole) < 35.0
    other = labels == (2 - target)
    in_front = other & result.mask.kept
    assert np.array_equal(result.image[in_front], image[in_front])  # the other person is kept where nearer
    untouched = result.fill == 0
    assert np.array_equal(result.image[untouched], image[untouched])


def test_an_object_behind_the_wall_is_hidden_and_one_in_front_shows(episode):
    ep, _, frame, image = episode
    camera, labels, _, meshes = _frame_truth(episode)
    depth = frame_set_depth(ep.truth_path.parent, frame)
    free = np.argwhere((labels == 0) & np.isfinite(depth) & (depth > 1.0))
    r, c = free[len(free) // 2]
    ray = camera.camtoworld[:3, :3] @ np.linalg.solve(camera.K, [c + 0.5, r + 0.5, 1.0])  # camera z = 1
    box = primitive_mesh(PrimitiveObject(shape="box", size=(0.2, 0.2, 0.2)))

    def at(z: float):
        pose = ObjectPose(position=tuple(camera.centre + z * ray))
        return insert_object(image, camera, posed_object(box, pose), (255, 0, 0), meshes, set_depth=depth)

    behind = at(depth[r, c] + 0.4)  # past the set surface: in or behind the wall
    assert behind.visible.sum() == 0 and np.array_equal(behind.image, image)
    front = at(depth[r, c] * 0.6)
    assert front.visible[r, c] and front.visible.sum() > 20
    assert np.abs(front.image[front.visible].astype(int) - image[front.visible]).max() > 30


def test_an_object_behind_a_person_is_hidden_by_the_person(episode):
    ep, _, frame, image = episode
    camera, labels, _, meshes = _frame_truth(episode)
    depth = frame_set_depth(ep.truth_path.parent, frame)
    person = frame.people[1]
    rows, cols = np.nonzero(labels == 2)
    r, c = int(np.median(rows)), int(np.median(cols))
    person_z = float(np.median(person.joints_depth))
    assert depth[r, c] > person_z + 0.5  # room behind the person for the object
    ray = camera.camtoworld[:3, :3] @ np.linalg.solve(camera.K, [c + 0.5, r + 0.5, 1.0])
    ball = posed_object(primitive_mesh(PrimitiveObject(shape="sphere", size=(0.15, 0.15, 0.15))),
                        ObjectPose(position=tuple(camera.centre + (person_z + 0.4) * ray)))
    hidden = insert_object(image, camera, ball, (0, 255, 0), meshes, set_depth=depth)
    shown = insert_object(image, camera, ball, (0, 255, 0), [], set_depth=depth)
    assert not hidden.visible[r, c] and shown.visible[r, c]
    assert mask_iou(hidden.visible, shown.visible) < 0.5


def test_meshes_are_read_from_obj_and_glb_and_garbage_is_refused():
    box = trimesh.creation.box(extents=(1, 2, 3))
    obj = trimesh.exchange.obj.export_obj(box).encode()
    verts, faces = mesh_from_bytes(obj, "obj")
    assert np.allclose(verts.max(0) - verts.min(0), (1, 2, 3)) and len(faces) == 12
    glb = glb_bytes(box.vertices.astype(np.float32), box.faces.astype(np.uint32),
                    vertex_normals(box.vertices, box.faces))
    verts, faces = mesh_from_bytes(glb, "glb")
    assert len(faces) == 12 and np.allclose(np.ptp(verts, axis=0), (1, 2, 3), atol=1e-5)
    for junk, kind in ((b"not a mesh at all", "glb"), (b"hello\nworld\n", "obj"), (b"", "obj")):
        with pytest.raises(InputError):
            mesh_from_bytes(junk, kind)


def test_a_pose_in_metres_needs_the_world_scale():
    box = primitive_mesh(PrimitiveObject(shape="box", size=(1.0, 1.0, 1.0)))
    pose = ObjectPose(position=(1.0, 0.0, 0.0), scale=0.5, unit="m")
    with pytest.raises(InputError, match="world_scale"):
        posed_object(box, pose)
    verts, _ = posed_object(box, pose, WorldScale(metres_per_unit=0.25, source="shot_changes", samples=3))
    assert np.allclose(verts.mean(0), (4.0, 0.0, 0.0)) and np.allclose(np.ptp(verts, axis=0), 2.0)
    turned, _ = posed_object(box, ObjectPose(position=(0, 0, 0), rotation_deg=(0, 0, 45)))
    assert np.isclose(turned[:, 0].max(), np.sqrt(0.5))


def test_people_drawn_into_a_view_cover_the_pixels_they_cover_in_the_frame(episode):
    camera, labels, render, meshes = _frame_truth(episode)
    view = render(camera.K, camera.camtoworld, camera.width, camera.height)
    drawn = with_people(view, camera, meshes, [0, 1])
    on_people = drawn.depth < view.depth - 1e-4  # a body in front of the set
    assert mask_iou(on_people, labels > 0) > 0.9
    changed = np.abs(drawn.rgb.astype(int) - view.rgb).max(-1) > 0
    near = cv2.dilate((labels > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert changed.any() and not (changed & ~near).any()  # the set is untouched away from the people


def test_a_set_depth_margin_shows_an_object_a_foggy_nerf_would_hide(episode):
    """A stand-in NeRF whose depth is 20 % too near (fog): an object just in front of the true set is hidden by it,
    and shows once its depth is taken 25 % farther."""
    ep, _, frame, image = episode
    camera, labels, render, meshes = _frame_truth(episode)
    depth = frame_set_depth(ep.truth_path.parent, frame)
    free = np.argwhere((labels == 0) & np.isfinite(depth) & (depth > 1.0))
    r, c = free[len(free) // 2]
    ray = camera.camtoworld[:3, :3] @ np.linalg.solve(camera.K, [c + 0.5, r + 0.5, 1.0])
    box = posed_object(primitive_mesh(PrimitiveObject(shape="box", size=(0.1, 0.1, 0.1))),
                       ObjectPose(position=tuple(camera.centre + 0.9 * depth[r, c] * ray)))

    def foggy(K, c2w, width, height):
        out = render(K, c2w, width, height)
        return type(out)(rgb=out.rgb, depth=(out.depth * 0.8).astype(np.float32))

    hidden = insert_object(image, camera, box, (255, 0, 0), [], render=foggy)
    shown = insert_object(image, camera, box, (255, 0, 0), [], render=foggy, set_margin=0.25)
    assert not hidden.visible[r, c] and shown.visible[r, c]


def test_the_fill_ceiling_counts_what_another_frame_saw_of_the_hole(episode):
    """seen_elsewhere: of a hole of the frame's own set pixels, the other frame (another shot, another camera) sees a
    part; none of it where a person covers that frame, or where its set depth disagrees with the hole's point; the
    share is over the whole hole (pixels without a true set point count as unseen); the same-shot share
    counts the same shot's frames only."""
    ep, _, _, _ = episode
    truth, truth_dir = ep.truth, ep.truth_path.parent
    frame = truth.frames[0]
    others = [f for f in truth.frames if f.image_name != frame.image_name]
    depth, labels = frame_set_depth(truth_dir, frame), frame_labels(truth_dir, frame)
    hole = (labels == 0) & (depth > 0)
    seen = seen_elsewhere(truth, truth_dir, frame, hole)
    assert 0.05 < seen["seen_share"] < 1.0
    assert seen["seen_same_shot_share"] == (seen["seen_share"] if any(f.shot == frame.shot for f in others) else 0.0)
    maps = {f.image_name: (frame_set_depth(truth_dir, f), frame_labels(truth_dir, f)) for f in others}
    covered = {k: (d, np.ones_like(l)) for k, (d, l) in maps.items()}
    assert seen_elsewhere(truth, truth_dir, frame, hole, maps=covered)["seen_share"] == 0.0
    farther = {k: (1.1 * d, l) for k, (d, l) in maps.items()}
    assert seen_elsewhere(truth, truth_dir, frame, hole, maps=farther)["seen_share"] < 0.05 * seen["seen_share"]
    assert seen_elsewhere(truth, truth_dir, frame, hole, maps=maps) == seen
    right = hole.copy()
    right[:, : hole.shape[1] // 2] = False
    no_left = dict(maps)
    no_left[frame.image_name] = (np.where(right, depth, 0.0), labels)  # the hole's left half: no true set point
    assert seen_elsewhere(truth, truth_dir, frame, hole, maps=no_left)["seen_share"] == pytest.approx(
        seen_elsewhere(truth, truth_dir, frame, right)["seen_share"] * right.sum() / hole.sum())
