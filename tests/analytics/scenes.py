"""Small known-answer scenes for the analytics tests: posed anny actors turned into humans.json fits, cameras."""

from __future__ import annotations

import numpy as np

from services.humans.cameras import Camera
from services.humans.skeleton import FACE
from shared.contracts.boxes import Box
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.humans import BodyParameters, FrameHumans, HumansFile, PersonFit
from shared.contracts.keypoints import JOINT_NAMES
from shared.geometry.conventions import look_at
from shared.synthetic.sitcom.cast import BONE, Cast

WIDTH, HEIGHT = 320, 180


def camera_frame(name: str, eye, target, focal: float = 300.0, shot: str = "s0", time_s: float | None = None
                 ) -> CameraFrame:
    K = [[focal, 0.0, WIDTH / 2], [0.0, focal, HEIGHT / 2], [0.0, 0.0, 1.0]]
    return CameraFrame(image_name=name, width=WIDTH, height=HEIGHT, intrinsics=K,
                       camtoworld=look_at(np.asarray(eye, float), np.asarray(target, float)).tolist(),
                       registered=True, shot=shot, time_s=time_s)


def fit_of(posed, track_id: int, camera: CameraFrame, detection: int = 0) -> PersonFit:
    cam = Camera.from_frame(camera)
    px = cam.project(posed.joints)
    conf = np.ones(len(px))
    if posed.gaze @ (posed.head - cam.center) > 0:  # a detector does not see the face from behind
        conf[list(FACE)] = 0.0
    return PersonFit(
        track_id=track_id, detection=detection,
        box=Box(x0=float(px[:, 0].min()), y0=float(px[:, 1].min()), x1=float(px[:, 0].max()), y1=float(px[:, 1].max())),
        keypoints=np.c_[px, conf].tolist(),
        params=BodyParameters(orient=posed.orient.tolist(), transl=posed.transl.tolist(), pose=posed.pose.tolist(),
                              shape=posed.actor.phenotype.tolist()),
        joints_world=posed.joints.tolist(), joints_camera=cam.to_camera(posed.joints).tolist(),
        height_m=posed.actor.height_m, reprojection_error_px=0.0, cost=0.0, method="monocular", shape_from="free")


def humans_file(frames: list[tuple[CameraFrame, list[PersonFit]]]) -> HumansFile:
    return HumansFile(body_model="AnnyBody", joint_names=list(JOINT_NAMES), pose_bones=list(BONE),
                      shape_names=["gender", "age", "muscle", "weight", "height", "proportions"], structure_term=False,
                      frames=[FrameHumans(image_name=c.image_name, shot=c.shot, time_s=c.time_s, people=people)
                              for c, people in frames])


def cameras_file(frames: list[CameraFrame]) -> CamerasFile:
    return CamerasFile(frames=frames)


def standing(cast: Cast, actor, x: float, y: float, look: np.ndarray | None, yaw: float | None = None):
    """The actor standing at (x, y), body turned towards `look` (or yaw), head aimed at `look`."""
    if yaw is None:
        d = np.asarray(look, float)[:2] - [x, y]
        yaw = float(np.arctan2(d[0], -d[1]))
    return cast.pose(actor, np.array([x, y]), yaw, cast.base_pose(), look)
