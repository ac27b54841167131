"""POST /v1/episodes/{id}/edit and /render's people_frame on a tiny trained NeRF (Redis db 12; no worker)."""

from __future__ import annotations

import base64
import json
import shutil

import cv2
import numpy as np
import pytest

from services.humans import skeleton
from shared.contracts import artifacts as keys
from shared.contracts.humans import FrameHumans, HumansFile
from tests.api.test_api_scene import ACME, GLOBEX, camera_body, client, decode, post_render, trained  # noqa: F401


def stage_edit_inputs(folder, trained_out, scene) -> None:
    """Into an episode's artifact folder: the NeRF's artifacts, the frames, and a humans.json with nobody fitted."""
    shutil.copytree(trained_out, folder, dirs_exist_ok=True)
    (folder / keys.FRAMES_PREFIX).mkdir(parents=True, exist_ok=True)
    for name, rgb in scene.images.items():
        cv2.imwrite(str(folder / keys.FRAMES_PREFIX / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    humans = HumansFile(body_model="AnnyBody", joint_names=list(skeleton.JOINT_NAMES), pose_bones=[], shape_names=[],
                        structure_term=False, frames=[FrameHumans(image_name=f.image_name) for f in scene.cameras.frames])
    (folder / keys.HUMANS).parent.mkdir(parents=True, exist_ok=True)
    (folder / keys.HUMANS).write_text(humans.model_dump_json(by_alias=True))


@pytest.fixture
def edited(client, trained):  # noqa: F811
    c, prefix, ep = client
    stage_edit_inputs(prefix, trained[1], trained[0])
    return c, ep, trained[0], prefix


def _along_axis(scene, name: str, fraction: float) -> tuple[float, float, float]:
    """A point on the frame's optical axis at `fraction` of the set's depth there."""
    c2w = np.asarray(scene.cameras.by_name()[name].camtoworld)
    depth = float(scene.depths[name][20, 20])
    return tuple((c2w[:3, 3] + fraction * depth * c2w[:3, 2]).tolist())


def _insert(name: str, position, size: float, **extra) -> dict:
    return {"kind": "insert_object", "frame": name, "object": {"source": "primitive", "shape": "box",
                                                               "size": [size] * 3},
            "pose": {"position": list(position)}, "colour": [255, 0, 0],
            "render_downscale": 1,  # the occlusion checked pixel by pixel against the full-resolution depth
            **extra}


def post_edit(c, ep, body, headers=ACME):
    # json.dumps writes NaN and Infinity, which a client can send: the API must refuse them itself
    return c.post(f"/v1/episodes/{ep}/edit", content=json.dumps(body),
                  headers={**headers, "Content-Type": "application/json"})


def test_an_inserted_box_shows_in_front_of_the_set_and_hides_behind_it(edited):
    c, ep, scene, _ = edited
    name = scene.train_names[3]
    size = 0.15 * float(scene.depths[name][20, 20])
    frame = cv2.cvtColor(scene.images[name], cv2.COLOR_RGB2BGR)
    front = decode(post_edit(c, ep, _insert(name, _along_axis(scene, name, 0.4), size))).astype(int)
    assert front.shape == frame.shape
    changed = np.abs(front - frame).max(-1) > 40
    assert changed[20, 20] and front[20, 20, 2] > front[20, 20, 1] + 50  # red (BGR) at the centre
    assert not changed[:4].any() and not changed[-4:].any()  # away from the box the frame is untouched
    # three times wider at 1.6x the set's depth: shown only where the NeRF has no surface nearer than the box
    behind = decode(post_edit(c, ep, _insert(name, _along_axis(scene, name, 1.6), 3 * size))).astype(int)
    shown = np.abs(behind - frame).max(-1) > 40
    nerf_z = decode(post_render(c, ep, camera_body(scene, name, output="depth")), cv2.IMREAD_UNCHANGED) / 1000.0
    box_near_z = 1.6 * float(scene.depths[name][20, 20]) - 1.5 * size * np.sqrt(3)
    nearer_set = (nerf_z > 0) & (nerf_z < box_near_z)
    assert nearer_set[16:25, 16:25].mean() > 0.5 and not (shown & nearer_set).any()


def test_bad_edit_requests_are_typed_errors(edited):
    c, ep, scene, prefix = edited
    name = scene.train_names[3]
    good = _insert(name, _along_axis(scene, name, 0.4), 0.3)

    def error(body, status, code, *words):
        r = post_edit(c, ep, body)
        assert r.status_code == status, r.text
        assert r.json()["error"]["code"] == code
        for w in words:
            assert w in r.json()["error"]["message"], r.json()
        return r

    error({**good, "frame": "nope.png"}, 404, "not_found", "nope.png")
    error({"kind": "remove_person", "frame": name, "track_id": 7}, 404, "not_found", "track 7")
    error({**good, "pose": {"position": [0.0, float("nan"), 0.0]}}, 422, "invalid_input", "position")
    error({**good, "pose": {"position": [0.0, 0.0, 0.0], "scale": float("inf")}}, 422, "invalid_input", "scale")
    error({**good, "pose": {**good["pose"], "unit": "m"}}, 422, "invalid_input", "world_scale")
    junk = base64.b64encode(b"this is not a mesh").decode()
    error({**good, "object": {"source": "mesh", "format": "glb", "data_base64": junk}}, 422, "invalid_input", "GLB")
    error({**good, "object": {"source": "mesh", "format": "obj", "data_base64": "@@@"}}, 422, "invalid_input",
          "base64")
    error({**good, "kind": "explode"}, 422, "invalid_input")
    error({**good, "extra": 1}, 422, "invalid_input", "extra")
    error(_insert(name, _along_axis(scene, name, -1.0), 0.3), 422, "invalid_input", "behind the camera")
    assert post_edit(c, ep, good, headers=GLOBEX).status_code == 404
    (prefix / keys.NERF_CHECKPOINT).unlink()
    error(good, 409, "missing_artifact", "nerf job")
    (prefix / keys.HUMANS).unlink()
    error(good, 409, "missing_artifact", "humans stage")


def test_render_with_people_needs_the_humans_and_a_camera_that_sees_the_set(edited):
    c, ep, scene, prefix = edited
    name = scene.train_names[2]
    plain = decode(post_render(c, ep, camera_body(scene, name)))
    # a frame with nobody fitted: the set alone, as without people_frame
    assert np.array_equal(decode(post_render(c, ep, camera_body(scene, name, people_frame=name))), plain)
    r = post_render(c, ep, camera_body(scene, name, people_frame="nope.png"))
    assert r.status_code == 404 and "nope.png" in r.json()["error"]["message"]
    away = np.asarray(scene.cameras.by_name()[name].camtoworld)
    away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])  # turned round: looking out of the set
    away[:3, 3] = away[:3, 3] - 3 * away[:3, 2]  # and stepped back, out of the box
    r = post_render(c, ep, {**camera_body(scene, name), "camtoworld": away.tolist()})
    assert r.status_code == 422 and "nowhere near the set" in r.json()["error"]["message"]
    (prefix / keys.HUMANS).unlink()
    r = post_render(c, ep, camera_body(scene, name, people_frame=name))
    assert r.status_code == 409 and "humans stage" in r.json()["error"]["message"]
