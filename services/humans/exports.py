"""Exports of the fitted people: the sitcoms3D data-release form and GLB / OBJ meshes.

`human_data.json` follows the release's `human_data/<room>.json`: for every image, the list of its
detections, each with `openpose_keypoints` (BODY_25, 75 numbers x, y, confidence) and, where fitted,
the body fit. With the SMPL body model the fit is under `smpl` as the release has it: smplx.SMPL's
`global_orient`, `body_pose` (69: 23 joints, the unposed ones at rest), `betas` and
`camera_translation` (its `transl`) in that image's camera frame (OpenCV axes). With anny (the
default) it is under `anny` in the same spirit: `global_orient` (axis-angle) and `camera_translation`
(metres) of the body root in the camera frame, `body_pose` (axis-angle per posed bone, flattened),
`phenotype` (anny's six shape sliders). Both add the world-frame `world_orient` / `world_translation`
of our parameters (the translation in the world's unit, as humans.json: `world_scale.metres_per_unit` turns it
into metres), `track_id` and `method`. `camera_translation` is metres whatever the world's unit: the body is
expressed in the metric world's camera frame. `human_pairs.json` rows are `[img_a, idx_a, img_b, idx_b]`:
detection idx_a of img_a and idx_b of img_b are the same person across a shot change.
"""

from __future__ import annotations

import io

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.cameras import Camera
from shared.contracts.keypoints import KeypointFrame
from shared.contracts.humans import FrameHumans, PersonFit, ReidFile
from shared.geometry import glb


def openpose_body25(xy: np.ndarray, conf: np.ndarray) -> list[float]:
    b_xy, b_c = skeleton.to_body25(xy, conf)
    return np.concatenate([b_xy, b_c[:, None]], 1).reshape(-1).round(3).tolist()


def body_fit_entry(fit: PersonFit, cam: Camera, model: BodyModel, metres_per_unit: float = 1.0) -> tuple[str, dict]:
    """(block name, fitted body) of one detection in the release form: in metres in the camera frame (`cam`: the
    image's camera in the metric world); `world_translation` in the world's unit, as humans.json."""
    params = params_of([fit], torch.float64, metres_per_unit)
    block, values = model.release_parameters(params, torch.as_tensor(cam.R), torch.as_tensor(cam.t))
    entry = {k: v[0].double().numpy().round(6).tolist() for k, v in values.items()}
    return block, {**entry, "world_orient": fit.params.orient, "world_translation": fit.params.transl,
                   "track_id": fit.track_id, "method": fit.method}


def human_data(frames: list[FrameHumans], keypoints: dict[str, KeypointFrame], cameras: dict[str, Camera],
               model: BodyModel, metres_per_unit: float = 1.0) -> dict:
    """`cameras`: each image's camera in the metric world (world_scale.metric_cameras)."""
    out: dict[str, list[dict]] = {}
    for fh in frames:
        kp = keypoints.get(fh.image_name)
        dets = [] if kp is None else kp.people
        fits = {p.detection: p for p in fh.people}
        rows = []
        for d, person in enumerate(dets):
            row: dict = {"openpose_keypoints": openpose_body25(person.xy(), person.conf())}
            fit = fits.get(d)
            if fit is not None:
                block, entry = body_fit_entry(fit, cameras[fh.image_name], model, metres_per_unit)
                row[block] = entry
            rows.append(row)
        out[fh.image_name] = rows
    return out


def human_pairs(reid: ReidFile) -> list[list]:
    return [[sc.frame_a, m.detection_a, sc.frame_b, m.detection_b] for sc in reid.shot_changes for m in sc.matches]


def params_of(fits: list[PersonFit], dtype: torch.dtype, metres_per_unit: float = 1.0) -> BodyParams:
    """The fits' body parameters in the metric world (humans.json's `transl` is in the world's unit:
    HumansFile.world_scale)."""
    t = lambda rows: torch.tensor(np.asarray(rows, dtype=np.float64), dtype=dtype)  # noqa: E731
    return BodyParams(
        t([f.params.pose for f in fits]), t([f.params.orient for f in fits]),
        t([f.params.transl for f in fits]) * metres_per_unit, t([f.params.shape for f in fits]),
    )


def mesh_vertices(model: BodyModel, fits: list[PersonFit], metres_per_unit: float = 1.0) -> np.ndarray:
    """World vertices [N,V,3] of the fitted bodies, in the world's unit (metres / metres_per_unit)."""
    with torch.no_grad():
        return model(params_of(fits, model.dtype, metres_per_unit), "full").vertices.double().numpy() / metres_per_unit


def obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    buf = io.StringIO()
    np.savetxt(buf, vertices, fmt="v %.5f %.5f %.5f")
    faces = np.asarray(faces, dtype=np.int64)
    np.savetxt(buf, faces + 1, fmt="f " + " ".join(["%d"] * faces.shape[1]))
    return buf.getvalue().encode()


def glb_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary glTF of one body, smooth-shaded (per-vertex normals)."""
    return glb.glb_bytes(vertices, faces, normals=glb.vertex_normals(vertices, faces))
