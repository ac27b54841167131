"""The world's metric scale (services/humans/world_scale.py): a two-shot scene whose cameras are given in a world
of 0.25 m per unit, as an SfM reconstruction would give them; the stage measures the unit from the people seen at
the shot change, fits in metres and writes the people in the world's unit with the scale beside them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from evaluation.humans import metrics
from services.humans import inputs
from services.humans.config import HumansStageConfig
from services.humans.stage import SPEC, main
from services.humans.world_scale import ScaleSample, from_samples, metric_grid
from shared.contracts import artifacts as keys
from shared.contracts.humans import HumansFile, PeopleFile, WorldScale
from shared.contracts.sfm import SfmSummary
from shared.geometry.density_grid import DensityGrid, sample_density
from shared.stage_context import SilentContext
from shared.store.local import LocalStore
from tests.humans.test_humans_stage import CAMS, build_scene, stage_run

METRES_PER_UNIT = 0.25
HEIGHT_M = 1.72  # the height prior's mean: the measured scale is then exact


def reconstructed(out: Path) -> None:
    """An SfM report saying the cameras were reconstructed (not supplied): their world has its own unit."""
    report = SfmSummary(artifacts=[], frames=5, keyframes=5, registered=5, unregistered=[], points3d=0,
                        mean_reprojection_error_px=0.5, matching_strategy="exhaustive", used_known_cameras=False)
    (out / keys.SFM_REPORT).parent.mkdir(parents=True, exist_ok=True)
    (out / keys.SFM_REPORT).write_text(report.model_dump_json())


@pytest.fixture(scope="module")
def scaled(body, tmp_path_factory):
    scene = build_scene(tmp_path_factory.mktemp("world_scale"), body, METRES_PER_UNIT, HEIGHT_M)
    reconstructed(scene["out"])
    conf = SPEC.make_config({"keypoints": "openpose"})
    summary = main(conf, stage_run(scene["out"], SilentContext(), scene["episode"]), body=body)
    return {**scene, "summary": summary,
            "humans": HumansFile.model_validate_json((scene["out"] / keys.HUMANS).read_text()),
            "people": PeopleFile.model_validate_json((scene["out"] / keys.HUMANS_PEOPLE).read_text())}


def test_the_stage_measures_the_worlds_unit_from_the_shot_change(scaled):
    scale = scaled["humans"].world_scale
    assert scale is not None and scale.source == "shot_changes" and scale.samples == 2 and scale.people == 2
    assert abs(scale.metres_per_unit / METRES_PER_UNIT - 1) < 0.03, scale
    assert scaled["people"].world_scale == scale and scaled["summary"].world_scale == scale


def test_people_land_in_metres_once_scaled_and_keep_their_height(scaled):
    s = scaled["humans"].world_scale.metres_per_unit
    for f in scaled["humans"].frames:
        truth = scaled["truth"][f.image_name]
        assert len(f.people) == 2
        for p in f.people:
            joints_m = np.asarray(p.joints_world) * s
            err = float(metrics.mpjpe(joints_m, truth[p.detection]))
            assert err < (0.04 if p.method == "multishot" else 0.2), (f.image_name, p.method, err)
            assert p.reprojection_error_px < 8.0
    for person in scaled["people"].people:
        assert person.height_source == "shot_change" and abs(person.height_m / HEIGHT_M - 1) < 0.03  # as the scale


def test_the_body_parameters_rebuild_the_joints_in_the_worlds_unit(scaled, body):
    from services.humans.exports import params_of

    s = scaled["humans"].world_scale.metres_per_unit
    fit = scaled["humans"].frames[0].people[0]
    with torch.no_grad():
        joints = body(params_of([fit], body.dtype, s)).joints[0].double().numpy() / s
    assert np.allclose(joints, fit.joints_world, atol=1e-3)


def test_supplied_cameras_are_taken_as_metric(body, tmp_path):
    scene = build_scene(tmp_path, body, height_m=HEIGHT_M)
    conf = SPEC.make_config({"keypoints": "openpose", "multishot": {"fit": {"stages": [{"iters": 1}]}},
                             "monocular": {"n_yaw": 1, "flip": "off", "fit": {"stages": [{"iters": 1}]}}},
                            preset="quick")
    main(conf, stage_run(scene["out"], SilentContext(), scene["episode"]), body=body)
    scale = HumansFile.model_validate_json((scene["out"] / keys.HUMANS).read_text()).world_scale
    assert scale is not None and scale.source == "supplied_metric" and scale.metres_per_unit == 1.0


def test_a_metric_grid_keeps_every_rays_opacity():
    rng = np.random.default_rng(0)
    grid = DensityGrid.from_box(np.zeros(3), np.ones(3), 0.1, rng.uniform(0, 5, (11, 11, 11)).astype(np.float32))
    scaled_grid = metric_grid(grid, 2.5)
    pts = rng.uniform(0.05, 0.95, (50, 3))
    a = sample_density(grid, torch.as_tensor(pts, dtype=torch.float32)).numpy()
    b = sample_density(scaled_grid, torch.as_tensor(2.5 * pts, dtype=torch.float32)).numpy()
    assert np.allclose(b, a / 2.5, rtol=1e-4)  # density per metre: the same opacity over the 2.5x longer path


def test_every_person_counts_once_however_many_shot_changes_see_them():
    # Four shots of two frames; person A (track 0 in every shot) is measured at all three changes, B (track 1) once.
    local = {(k, d): (k // 2, d) for k in range(8) for d in range(2)}
    samples = [ScaleSample(s, 2 * s + 1, 2 * s + 2, 0, 0, 0.30, 10) for s in range(3)]
    samples.append(ScaleSample(0, 1, 2, 1, 1, 0.20, 10))
    scale = from_samples(samples, local)
    assert scale.samples == 4 and scale.people == 2
    assert scale.metres_per_unit == pytest.approx(0.25)  # a plain median of the samples would say 0.30


def test_no_ground_contact_in_a_world_of_unknown_scale(tmp_path):
    ctx = SilentContext()
    got = inputs.load_support(HumansStageConfig(), inputs.SetGrid(None), LocalStore(tmp_path), ctx, tmp_path,
                              list(CAMS.values()),
                              WorldScale(metres_per_unit=1.0, source="assumed"))
    assert got is None and any("scale is unknown" in w for w in ctx.warnings)


def test_two_different_people_do_not_measure_the_scale(body):
    from evaluation.humans.synthetic import person_from_joints, random_bodies
    from services.humans.world_scale import pair_scale, reference_joints

    joints = body(random_bodies(body, 2, seed=3)).joints.double().numpy()
    a, b = CAMS["a"], CAMS["b"]
    ref, conf = reference_joints(body, HEIGHT_M), HumansStageConfig().world_scale
    same = pair_scale(a, person_from_joints(a, joints[0]), b, person_from_joints(b, joints[0]), ref, conf)
    assert same is not None and same[1] == 12
    assert pair_scale(a, person_from_joints(a, joints[0]), b, person_from_joints(b, joints[1]), ref, conf) is None


def test_a_trusted_grid_without_a_floor_says_so_before_the_sfm_points_are_used(tmp_path):
    ctx = SilentContext()
    empty = DensityGrid.from_box(np.array([-3.0, -3.0, 0.0]), np.array([3.0, 3.0, 3.0]), 0.2)  # no matter at all
    got = inputs.load_support(HumansStageConfig(), inputs.SetGrid(empty), LocalStore(tmp_path), ctx, tmp_path,
                              list(CAMS.values()))
    assert got is None
    assert any("holds no floor" in w for w in ctx.warnings) and any("no floor found" in w for w in ctx.warnings)
