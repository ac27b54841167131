"""The applications' scorer and the analytics stage on a generated episode with known answers: the truth's own
bodies and cameras as the result (and a density grid of the true set) must score as the truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation.episode.applications import score_applications
from services.analytics import stage as analytics_stage
from services.pipeline.registry import stage_spec
from shared.contracts import artifacts as keys
from services.humans.skeleton import FACE
from shared.contracts.boxes import Box
from shared.contracts.humans import BodyParameters, FrameHumans, HumansFile, PersonFit, WorldScale
from shared.contracts.jobs import Stage
from shared.contracts.keypoints import JOINT_NAMES
from shared.geometry.density_grid import DensityGrid
from shared.geometry.similarity import Similarity
from shared.stage_context import SilentContext
from shared.stage_contract import StageRun
from shared.store.local import LocalStore
from shared.synthetic.sitcom import SitcomEpisode
from tests.humans.conftest import body  # noqa: F401  (the session's anny model)

IDENTITY = Similarity(scale=1.0, rotation=np.eye(3), translation=np.zeros(3))


def truth_as_result(episode: SitcomEpisode, out: Path) -> None:
    truth = episode.truth
    frames = []
    for f in truth.frames:
        people = []
        for p in f.people:
            if sum(p.joint_visible) < 4:
                continue
            px = np.asarray(p.joints_px)
            conf = np.ones(len(px))
            camera = np.asarray(truth.cameras.by_name()[f.image_name].camtoworld)
            if np.asarray(p.gaze) @ (np.asarray(p.head) - camera[:3, 3]) > 0:
                conf[list(FACE)] = 0.0  # a detector does not see the face from behind
            people.append(PersonFit(
                track_id=p.actor_id, detection=len(people),
                box=Box(x0=px[:, 0].min(), y0=px[:, 1].min(), x1=px[:, 0].max(), y1=px[:, 1].max()),
                keypoints=np.c_[px, conf].tolist(),
                params=BodyParameters(orient=p.body.orient, transl=p.body.transl, pose=p.body.pose,
                                      shape=p.body.phenotype),
                joints_world=p.joints_world, joints_camera=p.joints_world, height_m=1.7, reprojection_error_px=0.0,
                cost=0.0, method="monocular", shape_from="free"))
        frames.append(FrameHumans(image_name=f.image_name, shot=f.shot, time_s=f.time_s, people=people))
    humans = HumansFile(body_model="AnnyBody", joint_names=list(JOINT_NAMES), pose_bones=truth.pose_bones,
                        shape_names=truth.shape_names, structure_term=False, frames=frames,
                        world_scale=WorldScale(metres_per_unit=1.0, source="supplied_metric"))
    store = LocalStore(out)
    store.put_json(keys.HUMANS, humans)
    store.put_bytes(keys.CAMERAS, truth.cameras.to_json().encode())
    room = truth.set.room
    grid = DensityGrid.from_box(room.lo() - 0.2, room.hi() + 0.2, 0.05)
    occupied = truth.set.is_occupied(grid.voxel_centers_world()).reshape(grid.sigma.shape)
    grid = DensityGrid.create(np.where(occupied, 200.0, 0.0), grid.world_to_grid)
    grid.save(out / "density_grid.npz")
    store.put_file(keys.NERF_DENSITY_GRID, out / "density_grid.npz")


@pytest.mark.parametrize("face_pnp", [False, True])
def test_the_truth_as_result_scores_as_the_truth(episode, body, tmp_path, face_pnp):
    out = tmp_path / "result"
    truth_as_result(episode, out)
    work = tmp_path / "work"
    work.mkdir()
    conf = stage_spec(Stage.ANALYTICS).make_config({"plots": False, "gaze": {"face_pnp": face_pnp}})
    summary = analytics_stage.main(conf, StageRun(store=LocalStore(out), ctx=SilentContext(), work_dir=work), body=body)
    assert summary.gazes > 0 and summary.person_targets > 0
    s = score_applications(out, episode.truth, IDENTITY)
    for g in (s.gaze_all, s.gaze_visible_face):
        # the fitted head is the truth's own; the face PnP fits five joints that ride a little on the neck too
        assert g.people > 0 and g.pcgd_at_20 == 1.0 and g.mean_angular_error_deg < (1.5 if face_pnp else 0.01)
    assert s.gaze_all.targets > 0 and s.gaze_all.target_top1 == 1.0
    assert s.shot_scale_people > 0 and s.shot_scale_accuracy == 1.0
    assert s.fov_error_deg_max == pytest.approx(0.0, abs=1e-9)
    assert s.distance_error_m_median == pytest.approx(0.0, abs=1e-6) and s.distance_scale == "world_scale"
