"""The report's new scorers with known answers: cross-shot PCK / pelvis distance / MPJPE of fits built from the
tiny episode's own truth (exact, moved, in camera frame), and the re-ID baselines without 3D on drawn boxes."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.episode.ablations import HumansVariant, variant_options, write_openpose
from evaluation.episode.cross_shot import fits_in_world, score_cross_shot
from evaluation.episode.score import score_reid_matches
from evaluation.reid.baselines import (
    appearance_cost,
    assign,
    box_histogram,
    position_cost,
)
from services.humans.config import HumansStageConfig
from services.humans.keypoints.io import parse_openpose
from shared.contracts.boxes import Box
from shared.contracts.humans import BodyParameters, FrameHumans, HumansFile, PersonFit
from shared.contracts.keypoints import KeypointFrame, KeypointsFile, PersonKeypoints
from shared.geometry.similarity import Similarity
from shared.synthetic.sitcom import SitcomEpisode


def _fits(episode: SitcomEpisode, move=lambda joints, c2w: joints, method: str = "monocular") -> HumansFile:
    """A fit per true person seen well enough: keypoints = the true 2D, joints = `move`(true joints, camera)."""
    truth = episode.truth
    cams = truth.cameras.by_name()
    frames = []
    for frame in truth.frames:
        c2w = cams[frame.image_name].c2w()
        people = []
        for d, p in enumerate(q for q in frame.people if sum(q.joint_visible) >= 4 and q.box is not None):
            vis = np.asarray(p.joint_visible, float)
            joints = move(np.asarray(p.joints_world), c2w)
            people.append(PersonFit(
                track_id=p.actor_id, detection=d, box=p.box,
                keypoints=np.c_[p.joints_px, vis].tolist(),
                params=BodyParameters(orient=[0, 0, 0], transl=[0, 0, 0], pose=[[0, 0, 0]], shape=[0.5] * 6),
                joints_world=joints.tolist(), joints_camera=joints.tolist(), height_m=1.7,
                reprojection_error_px=0.0, cost=0.0, method=method, shape_from="free"))
        frames.append(FrameHumans(image_name=frame.image_name, shot=frame.shot, people=people))
    return HumansFile(body_model="anny", joint_names=truth.joint_names, pose_bones=["root"],
                      shape_names=truth.shape_names, structure_term=False, frames=frames)


IDENTITY = Similarity(scale=1.0, rotation=np.eye(3), translation=np.zeros(3))


def test_true_fits_score_perfectly_across_the_cut(episode: SitcomEpisode) -> None:
    score = score_cross_shot(_fits(episode), episode.truth.cameras, episode.truth, IDENTITY)
    assert score.fits > 0 and score.matched == score.fits and score.scored > 0
    assert score.pck_at_0_5 == pytest.approx(1.0)
    assert score.pelvis_distance_error_cm == pytest.approx(0.0, abs=1e-6)
    assert score.mpjpe_mm == pytest.approx(0.0, abs=1e-6)
    # another method's fits are not this table's
    assert score_cross_shot(_fits(episode, method="multishot"), episode.truth.cameras, episode.truth,
                            IDENTITY).fits == 0


def test_fits_pushed_along_their_ray_look_right_in_their_own_view_but_not_across_the_cut(
        episode: SitcomEpisode) -> None:
    def push(joints: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        centre = c2w[:3, 3]  # scaled about the camera: the same pixels in the own view, 1.5x the distance
        return centre + 1.5 * (joints - centre)

    fits = _fits(episode, push)
    score = score_cross_shot(fits, episode.truth.cameras, episode.truth, IDENTITY)
    true_distance = []
    for frame in episode.truth.frames:
        c = episode.truth.cameras.by_name()[frame.image_name].c2w()[:3, 3]
        true_distance += [np.linalg.norm(np.mean(np.asarray(p.joints_world)[[11, 12]], 0) - c)
                          for p in frame.people if sum(p.joint_visible) >= 4 and p.box is not None]
    assert score.pelvis_distance_error_cm == pytest.approx(100 * 0.5 * np.median(true_distance), rel=1e-6)
    assert score.pck_at_0_5 < 0.8  # the depth error shows from the other camera


def test_camera_frame_fits_are_brought_into_the_world(episode: SitcomEpisode) -> None:
    def to_camera(joints: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        return (joints - c2w[:3, 3]) @ c2w[:3, :3]

    fits = _fits(episode, to_camera)
    raw = score_cross_shot(fits, episode.truth.cameras, episode.truth, IDENTITY)
    assert raw.pck_at_0_5 < 0.2
    placed = fits_in_world(fits, episode.truth.cameras, frozenset({"monocular"}))
    score = score_cross_shot(placed, episode.truth.cameras, episode.truth, IDENTITY)
    assert score.pck_at_0_5 == pytest.approx(1.0) and score.mpjpe_mm == pytest.approx(0.0, abs=1e-3)


def _shirt_frame(colours: list[tuple[int, int, int]], xs: list[int]) -> tuple[np.ndarray, list[Box]]:
    rgb = np.full((120, 200, 3), 128, np.uint8)
    boxes = []
    for colour, x in zip(colours, xs):
        rgb[20:100, x:x + 30] = colour
        boxes.append(Box(x0=x, y0=20, x1=x + 30, y1=100))
    return rgb, boxes


RED, BLUE, GREEN = (200, 30, 30), (30, 30, 200), (30, 200, 30)


def test_appearance_baseline_follows_the_colours_and_leaves_a_stranger_alone() -> None:
    a, boxes_a = _shirt_frame([RED, BLUE], [20, 140])
    b, boxes_b = _shirt_frame([BLUE, RED, GREEN], [20, 90, 150])  # reverse shot: sides swapped, a third person
    hist = box_histogram(a, boxes_a[0])
    assert hist.sum() == pytest.approx(1.0) and hist.max() == pytest.approx(1.0)  # one colour, one bin
    cost = appearance_cost(a, boxes_a, b, boxes_b)
    assert cost[0, 1] == pytest.approx(0.0, abs=1e-6) and cost[1, 0] == pytest.approx(0.0, abs=1e-6)
    assert cost[0, 0] == pytest.approx(1.0, abs=1e-6) and cost[0, 2] == pytest.approx(1.0, abs=1e-6)
    assert sorted(assign(cost, 0.5)) == [(0, 1), (1, 0)]


def test_position_baseline_matches_where_people_stand() -> None:
    boxes_a = [Box(x0=10, y0=10, x1=50, y1=110), Box(x0=150, y0=10, x1=190, y1=110)]
    boxes_b = [Box(x0=30, y0=10, x1=70, y1=110), Box(x0=150, y0=60, x1=190, y1=110)]
    cost = position_cost(boxes_a, (200, 120), boxes_b, (200, 120))
    assert cost[0, 0] == pytest.approx(20 / 200)  # moved 20 px, same size
    assert cost[1, 1] == pytest.approx(25 / 200 + 50 / 120)  # centre 25 px lower, half the height
    assert assign(cost, 0.25) == [(0, 0)]  # the shrunk box is someone else


def test_reid_matches_are_scored_against_the_true_pairs(episode: SitcomEpisode) -> None:
    truth = episode.truth
    frames = []
    for frame in truth.frames:  # detections = the true people, in reverse order in every frame
        people = [p for p in frame.people if sum(p.joint_visible) >= 4 and p.box is not None][::-1]
        frames.append(KeypointFrame(image=frame.image_name, people=[
            PersonKeypoints(joints=np.asarray(p.joints_px).tolist(), confidence=np.asarray(p.joint_visible, float).tolist(),
                            box=p.box, score=1.0) for p in people]))
    keypoints = KeypointsFile(source="detect", frames=frames)
    by_name = {f.image: f for f in frames}
    actors = {f.image_name: [p.actor_id for p in f.people if sum(p.joint_visible) >= 4 and p.box is not None][::-1]
              for f in truth.frames}
    right, wrong = {}, {}
    for c in truth.shot_changes:
        ids_a, ids_b = actors[c.frame_a], actors[c.frame_b]
        right[(c.frame_a, c.frame_b)] = [(i, ids_b.index(a)) for i, a in enumerate(ids_a) if a in ids_b]
        wrong[(c.frame_a, c.frame_b)] = [(i, j) for i, a in enumerate(ids_a) for j, b in enumerate(ids_b) if a != b]
    assert sum(map(len, right.values())) > 0 and by_name
    perfect = score_reid_matches(right, keypoints, truth)
    assert (perfect.precision, perfect.recall, perfect.f1) == (1.0, 1.0, 1.0)
    assert perfect.predicted_pairs == perfect.true_pairs == sum(map(len, right.values()))
    none_right = score_reid_matches(wrong, keypoints, truth)
    assert none_right.precision == 0.0 and none_right.recall == 0.0


def test_variant_options_only_override_the_humans_stage(tmp_path) -> None:
    variant = HumansVariant(name="x", rows={"multishot": "x"}, humans={"multishot": {"fit": {"weights": {"glob": 0.0}}}})
    options = variant_options({"preset": "quick", "nerf": {"heldout_renders": 2}}, variant)
    assert options["preset"] == "quick" and options["nerf"] == {"heldout_renders": 2}
    conf = HumansStageConfig.model_validate(options["humans"])
    assert conf.multishot.fit.weights.glob == 0.0 and conf.keypoints.source == "openpose"
    # the shared 2D goes through OpenPose files the stage parses back to the same joints
    xy = np.zeros((23, 2))
    xy[:, 0], xy[:, 1] = np.arange(23) * 3 + 10, np.arange(23) * 2 + 5
    person = PersonKeypoints(joints=xy.tolist(), confidence=[0.9] * 23, box=Box(x0=0, y0=0, x1=100, y1=60), score=0.9)
    write_openpose(KeypointsFile(source="detect", frames=[KeypointFrame(image="images/a_00.png", people=[person])]),
                   tmp_path)
    parsed = parse_openpose(tmp_path / "images" / "a_00_keypoints.json", layout="body25", image="images/a_00.png")
    np.testing.assert_allclose(parsed.people[0].xy(), xy, atol=1e-3)


def test_variants_fit_the_shared_openpose_files_with_the_detections_own_layout_settings() -> None:
    """The shared 2D is BlazePose's, parsed back as body25: the variants lower the seated fit's hips as the demo's
    run did (MultiShotConfig.seated_hip_shift, here switched on), and a variant's own override of that layout's shift
    carries over."""
    on = {"multishot": {"seated_hip_shift": {"blazepose33": 0.13}}}
    plain = HumansVariant(name="ours", rows={"multishot": "ours"}, humans=on)
    for variant, want in ((plain, 0.13),
                          (plain.model_copy(update={"humans": {"multishot": {"seated_hip_shift": {"blazepose33": 0.0}}}}), 0.0)):
        conf = HumansStageConfig.model_validate(variant_options({"preset": "quick"}, variant, "blazepose33")["humans"])
        assert conf.multishot.seated_hip_shift["body25"] == want
    conf = HumansStageConfig.model_validate(variant_options({"preset": "quick"}, plain)["humans"])
    assert "body25" not in conf.multishot.seated_hip_shift
