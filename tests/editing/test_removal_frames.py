"""Person removal filled from other frames, and insertion hidden by the frame's person mask, with known answers on
a small generated episode: the set behind a person is seen in other frames of the episode (its people move, its
cameras recur), so warping their pixels with the true cameras and the true set depth must give the true
background back, whatever the stand-in for the NeRF renders."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from evaluation.episode.editing import (frame_labels, frame_set_depth, lit_set_image, mask_iou, psnr_inside,
                                        truth_camera, truth_people, truth_set_renderer)
from services.editing.insertion import insert_object, masked_people_depth
from services.editing.layers import shrink_mask
from services.editing.meshes import posed_object, primitive_mesh
from services.editing.removal import SourceView, boxes_mask, channel_gain, remove_person, viewpoint_order
from services.nerf.export import CameraRender
from services.persons.masker import dilate_mask
from shared.contracts.editing import ObjectPose, PrimitiveObject, RemovalFill
from tests.editing.episodes import actor_episode

SMALL = {"seed": 7, "n_actors": 2, "n_cameras": 2, "n_shots": 3, "shot_seconds": (3.0, 3.0), "fps": 1.0,
         "width": 160, "height": 96, "texels_per_m": 60.0, "write_video": False, "lighting_change": 0.15}
GREY = 128


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    ep, body = actor_episode(tmp_path_factory, "edit_frames", SMALL)
    images = {f.image_name: cv2.cvtColor(cv2.imread(str(ep.episode_dir / f.image_name)), cv2.COLOR_BGR2RGB)
              for f in ep.truth.frames}
    return ep, body, images


def _grey_set(truth, depth_scale: float = 1.0):
    """The true set's depth with a flat grey colour: a stand-in NeRF whose colour is wrong everywhere (and, with
    `depth_scale`, its depth too)."""
    true = truth_set_renderer(truth)

    def render(K, c2w, width, height) -> CameraRender:
        out = true(K, c2w, width, height)
        return CameraRender(rgb=np.full_like(out.rgb, GREY), depth=(out.depth * depth_scale).astype(np.float32))

    return render


def _scene(episode, name: str):
    ep, body, images = episode
    frame = next(f for f in ep.truth.frames if f.image_name == name)
    camera = truth_camera(ep.truth, name)
    labels = frame_labels(ep.truth_path.parent, frame)
    background, _ = lit_set_image(ep.truth, camera, images[name], labels == 0)
    return frame, camera, labels, background, truth_people(ep.truth, frame, body)


def _sources(episode, target_name: str, point: np.ndarray, shots: set[str] | None = None) -> list[SourceView]:
    ep, _, images = episode
    by_name = {f.image_name: f for f in ep.truth.frames}
    target_shot = by_name[target_name].shot
    frames = [f for f in ep.truth.frames if f.image_name != target_name and (shots is None or f.shot in shots)]
    cameras = [truth_camera(ep.truth, f.image_name) for f in frames]
    same = [f.shot == target_shot for f in frames]
    views = []
    for i in viewpoint_order(truth_camera(ep.truth, target_name), point, cameras, same):
        labels = frame_labels(ep.truth_path.parent, frames[i])
        mask = dilate_mask(labels > 0, 2) > 0
        views.append(SourceView(camera=cameras[i], person=lambda mask=mask: mask, same_shot=same[i],
                                image=lambda name=frames[i].image_name: images[name]))
    return views


def _best_target(episode) -> tuple[str, int]:
    """A frame and person whose pixels other frames see the set behind: the person seen largest."""
    ep = episode[0]
    frame, k = max(((f, k) for f in ep.truth.frames for k in range(len(f.people))),
                   key=lambda fk: fk[0].people[fk[1]].visible_pixels)
    return frame.image_name, k


def test_other_frames_give_back_the_true_background_where_the_nerf_is_wrong(episode):
    ep = episode[0]
    name, k = _best_target(episode)
    frame, camera, labels, background, meshes = _scene(episode, name)
    image = episode[2][name]
    point = meshes[k][0].mean(0)

    def remove(sources, fill=RemovalFill()):
        return remove_person(image, camera, meshes, k, _grey_set(ep.truth), labels > 0, dilate_px=2, feather_px=2,
                             sources=sources, fill=fill)

    same_shot = remove(_sources(episode, name, point, {frame.shot}))  # the same camera, the people elsewhere
    hole, warped = same_shot.mask.hole, same_shot.mask.hole & same_shot.from_frames
    assert (labels == k + 1).sum() > 50 and hole[labels == k + 1].all()
    assert same_shot.sources_used >= 1 and warped.sum() > 100
    assert psnr_inside(same_shot.image, background, warped) > 33.0  # the true set there, to the pixel
    every = remove(_sources(episode, name, point))  # other cameras too: wider views, seen coarser
    assert every.from_frames.sum() > 3 * warped.sum() and every.from_frames[hole].mean() > 0.5
    assert psnr_inside(every.image, background, hole & every.from_frames) > 24.0
    alone = remove([], RemovalFill(source_frames=0))  # without other frames the grey stand-in is all there is
    assert not alone.from_frames.any()
    assert psnr_inside(alone.image, background, hole & every.from_frames) + 6 < \
        psnr_inside(every.image, background, hole & every.from_frames)


def test_a_frame_under_another_light_is_matched_to_the_frame(episode):
    ep = episode[0]
    name, k = _best_target(episode)
    frame, camera, labels, background, meshes = _scene(episode, name)
    image = episode[2][name]
    gains = np.array([1.25, 0.8, 1.1])
    relit = [dataclasses.replace(s, image=lambda s=s: np.clip(s.image() * gains, 0, 255).astype(np.uint8))
             for s in _sources(episode, name, meshes[k][0].mean(0), {frame.shot})]

    def fill(match: bool):
        return remove_person(image, camera, meshes, k, _grey_set(ep.truth), labels > 0, dilate_px=2, feather_px=2,
                             sources=relit, fill=RemovalFill(colour_match=match))

    matched, raw = fill(True), fill(False)
    warped = matched.mask.hole & matched.from_frames & raw.from_frames
    assert warped.sum() > 100
    assert psnr_inside(matched.image, background, warped) > 30.0
    assert psnr_inside(raw.image, background, warped) + 6 < psnr_inside(matched.image, background, warped)


def test_a_source_whose_own_depth_disagrees_gives_nothing(episode):
    ep = episode[0]
    name, k = _best_target(episode)
    frame, camera, labels, background, meshes = _scene(episode, name)
    image = episode[2][name]
    target_depth = _grey_set(ep.truth)
    far_sources = _grey_set(ep.truth, depth_scale=1.5)  # every other viewpoint sees something else there

    def render(K, c2w, width, height):
        same = np.allclose(c2w, camera.camtoworld)
        return (target_depth if same else far_sources)(K, c2w, width, height)

    moved = [s for s in _sources(episode, name, meshes[k][0].mean(0))
             if np.linalg.norm(s.camera.centre - camera.centre) > 0.1]
    assert moved
    # the control: where their depth agrees, the same sources give pixels
    agreeing = remove_person(image, camera, meshes, k, target_depth, labels > 0, dilate_px=2, feather_px=2,
                             sources=moved)
    assert agreeing.from_frames.any() and agreeing.sources_used > 0
    res = remove_person(image, camera, meshes, k, render, labels > 0, dilate_px=2, feather_px=2, sources=moved)
    assert not res.from_frames.any() and res.sources_used == 0


def test_channel_gain_is_robust_to_a_few_wrong_pixels():
    rng = np.random.default_rng(0)
    src = rng.uniform(20, 200, (500, 3))
    dst = src * [1.2, 0.9, 1.05]
    dst[:40] = 255 - dst[:40]  # a person the mask missed
    assert np.allclose(channel_gain(src, dst), [1.2, 0.9, 1.05], atol=0.01)


def test_shrinking_a_dilated_mask_gives_the_mask_back():
    mask = np.zeros((80, 120), bool)
    cv2.circle(mask.view(np.uint8), (60, 40), 20, 1, -1)
    mask[30:70, 55:65] = True
    grown = dilate_mask(mask, 6) > 0
    assert grown.sum() > mask.sum() + 300
    assert mask_iou(shrink_mask(grown, 6), mask) > 0.97


def test_the_person_mask_hides_an_object_where_a_misplaced_body_would_not(episode):
    """A body fitted 0.25 m beside where the person is: its silhouette hides the wrong pixels; the frame's mask
    at that body's depth hides the right ones."""
    ep = episode[0]
    name, k = _best_target(episode)
    frame, camera, labels, _, meshes = _scene(episode, name)
    image = episode[2][name]
    depth = frame_set_depth(ep.truth_path.parent, frame)
    rows, cols = np.nonzero(labels == k + 1)
    r = int(np.median(rows))
    c = int(cols[rows == r].max())  # the person's edge: the ball half hidden
    person_z = float(np.median(frame.people[k].joints_depth))
    ray = camera.camtoworld[:3, :3] @ np.linalg.solve(camera.K, [c + 0.5, r + 0.5, 1.0])
    ball = posed_object(primitive_mesh(PrimitiveObject(shape="sphere", size=(0.3, 0.3, 0.3))),
                        ObjectPose(position=tuple(camera.centre + (person_z + 0.35) * ray)))
    want = insert_object(image, camera, ball, (0, 255, 0), meshes, set_depth=depth).visible
    aside = camera.camtoworld[:3, 0] * 0.25
    misplaced = [(v + aside, f) if i == k else (v, f) for i, (v, f) in enumerate(meshes)]
    by_meshes = insert_object(image, camera, ball, (0, 255, 0), misplaced, set_depth=depth).visible
    by_mask = insert_object(image, camera, ball, (0, 255, 0), misplaced, set_depth=depth, person_mask=labels > 0).visible
    assert want.sum() > 20
    assert mask_iou(by_mask, want) > 0.9 > mask_iou(by_meshes, want) + 0.1
    # a masked region no fitted body touches hides nothing (how far it is is unknown)
    lone = np.zeros_like(labels, bool)
    lone[:10, :10] = True
    assert np.isinf(masked_people_depth(camera, misplaced, lone)).all()


def test_a_camera_that_sees_the_set_behind_a_person_but_not_the_person_is_a_source():
    """The set behind a person lies farther along the ray: a camera turned so the person is just outside its image
    still sees that set, so it is ordered among the candidates (by parallax); a camera behind the point is not."""
    from shared.synthetic.render import PinholeCamera

    def looking(centre, target, width=160):
        z = np.asarray(target, float) - centre
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = np.stack([x, np.cross(z, x), z], 1), centre
        return PinholeCamera(np.array([[100.0, 0, width / 2], [0, 100.0, 48], [0, 0, 1]]), c2w, width, 96)

    point = np.array([0.0, 3.0, 1.0])
    frame = looking(np.zeros(3) + [0, 0, 1.0], point)
    aside = looking(np.array([0.3, 0.0, 1.0]), point + [3.0, 0.0, 0.0])  # the person left of its image
    assert not (0 <= aside.project(point[None])[0][0, 0] < aside.width)
    behind = looking(np.array([0.0, 6.0, 1.0]), point + [0.0, 6.0, 0.0])  # the point behind it
    near = looking(np.array([0.1, 0.0, 1.0]), point)
    assert viewpoint_order(frame, point, [aside, behind, near], [False, False, False]) == [2, 0]


def test_a_source_mask_shrunk_by_its_dilation_frees_the_band_around_its_people(tmp_path):
    """source_mask "segmented": a source frame's stored mask, grown by the ingest, is shrunk back by that dilation,
    so the set seen just beside its people can fill a hole; "stored" keeps the band out."""
    from services.editing.episode import _source_people
    from shared.store.local import LocalStore

    person = np.zeros((60, 80), bool)
    person[20:40, 30:45] = True
    stored = dilate_mask(person, 6) > 0
    store = LocalStore(tmp_path)
    store.put_bytes("masks/a.png", cv2.imencode(".png", stored.astype(np.uint8) * 255)[1].tobytes())
    as_stored = _source_people(store, "a.png", person.shape, [], 0.2)
    segmented = _source_people(store, "a.png", person.shape, [], 0.2, grown_px=6)
    assert as_stored.sum() == stored.sum()
    assert segmented[person].all() and segmented.sum() < 1.2 * person.sum() < as_stored.sum()


def test_a_source_frame_s_missed_people_are_kept_out_of_the_fill(tmp_path):
    """source_absent_tracks: the boxes of the tracks the source frame's detector missed join its person mask (an
    empty mask here: nobody detected), so their pixels are no set to copy."""
    from services.editing.episode import _source_people
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path)
    store.put_bytes("masks/a.png", cv2.imencode(".png", np.zeros((60, 80), np.uint8))[1].tobytes())
    absent = [(30.0, 20.0, 45.0, 40.0)]
    without = _source_people(store, "a.png", (60, 80), [], 0.2)
    held = _source_people(store, "a.png", (60, 80), [], 0.2, absent=absent)
    assert not without.any()
    assert held[20:40, 30:45].all() and np.array_equal(held, boxes_mask((60, 80), absent))
    assert not held[:10].any() and not held[50:].any() and not held[:, :20].any() and not held[:, 55:].any()
