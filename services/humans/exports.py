"""Exports of the fitted people: the sitcoms3D data-release form, GLB / OBJ meshes, and one scene GLB.

`human_data.json` follows the release's `human_data/<room>.json`: for every image (named as the release's
cameras.json names it: inside its `images/` folder), the list of its detections, each with `openpose_keypoints`
(BODY_25, 75 numbers x, y, confidence) and, where fitted, the body fit. With the SMPL body model the fit is under
`smpl` as the release has it: smplx.SMPL's `global_orient`, `body_pose` (69: 23 joints, the unposed ones at rest),
`betas` (10) and `camera_translation` (its `transl`) in metres in that image's camera frame (OpenCV axes), and
`colmap_rescale`, the metres per COLMAP world unit: the release's notebook poses the body in the camera, moves it
by the COLMAP camtoworld whose translation it multiplies by `colmap_rescale`, then divides by it to land in the
COLMAP world. With anny (the default) it is under `anny` in the same spirit: `global_orient` (axis-angle) and
`camera_translation` (metres) of the body root in the camera frame, `body_pose` (axis-angle per posed bone,
flattened), `phenotype` (anny's six shape sliders), `colmap_rescale`. Both add the world-frame `world_orient` /
`world_translation` of our parameters (world units), `track_id` and `method`. `human_pairs.json` rows are
`[img_a, idx_a, img_b, idx_b]`: detection idx_a of img_a and idx_b of img_b are the same person across a shot
change.

Metric scale: humans.json's `world_scale.metres_per_unit` (absent: 1, the world taken as metric, as the fits
assume). World joints and translations are in world units, the bodies in metres: a body in the world is its
metric mesh placed at `transl x metres_per_unit` in the metric world, divided back by `metres_per_unit`. A frame
without a registered camera was fitted in its own (metric) camera frame: scale 1.

The viewer files (body GLBs, `scene.glb`) are in glTF's frame (+Y up: `services.nerf.export.gltf_from_world`)
and in metres where the scale is known, else in SfM units; their scene `extras` say which and carry the way back
(`world_from_file`). The `*_colmap.glb` body files stay in the SfM world.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.cameras import Camera
from services.humans.world_scale import metric_cameras
from services.nerf.export import gltf_from_world, mesh_surface, read_mesh_ply, viewer_c2w, viewer_mesh_extras
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import release_image_name
from shared.contracts.humans import FrameHumans, HumansFile, PersonFit, ReidFile, WorldScale
from shared.contracts.keypoints import KeypointFrame
from shared.errors import InputError, Sitcoms3dError
from shared.geometry import glb
from shared.geometry.density_grid import DensityGrid
from shared.store.base import ObjectStore


def openpose_body25(xy: np.ndarray, conf: np.ndarray) -> list[float]:
    b_xy, b_c = skeleton.to_body25(xy, conf)
    return np.concatenate([b_xy, b_c[:, None]], 1).reshape(-1).round(3).tolist()


def metres_per_unit(scale: WorldScale | None) -> float:
    """The world's metres per unit from humans.json's `world_scale` (absent: 1, the world taken as metric)."""
    return 1.0 if scale is None else float(scale.metres_per_unit)


def fit_scale(calibrated: bool, world_metres_per_unit: float) -> float:
    """Metres per unit of the frame a fit lives in: the world's, or 1 for an uncalibrated frame's camera frame."""
    return world_metres_per_unit if calibrated else 1.0


def body_fit_entry(fit: PersonFit, cam: Camera, model: BodyModel, world_metres_per_unit: float = 1.0) -> tuple[str, dict]:
    """(block name, fitted body) of one detection in the release form: the body model's parameters in the image's
    metric camera frame, and `colmap_rescale` (metres per world unit)."""
    s = fit_scale(fit.calibrated, world_metres_per_unit)
    metric = metric_cameras([cam], s)[0]
    block, values = model.release_parameters(params_of([fit], torch.float64, world_metres_per_unit),
                                             torch.as_tensor(metric.R), torch.as_tensor(metric.t))
    entry = {k: v[0].double().numpy().round(6).tolist() for k, v in values.items()}
    return block, {**entry, "colmap_rescale": s, "world_orient": fit.params.orient,
                   "world_translation": fit.params.transl, "track_id": fit.track_id, "method": fit.method}


def human_data(frames: list[FrameHumans], keypoints: dict[str, KeypointFrame], cameras: dict[str, Camera],
               model: BodyModel, world_metres_per_unit: float = 1.0) -> dict:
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
                block, entry = body_fit_entry(fit, cameras[fh.image_name], model, world_metres_per_unit)
                row[block] = entry
            rows.append(row)
        out[release_image_name(fh.image_name)] = rows
    return out


def human_pairs(reid: ReidFile) -> list[list]:
    return [[release_image_name(sc.frame_a), m.detection_a, release_image_name(sc.frame_b), m.detection_b]
            for sc in reid.shot_changes for m in sc.matches]


def params_of(fits: list[PersonFit], dtype: torch.dtype, world_metres_per_unit: float = 1.0) -> BodyParams:
    """The fits' parameters with their translations in metres (`fit_scale`): the body model's own units."""
    t = lambda rows: torch.tensor(np.asarray(rows, dtype=np.float64), dtype=dtype)  # noqa: E731
    scales = t([[fit_scale(f.calibrated, world_metres_per_unit)] for f in fits])
    return BodyParams(
        t([f.params.pose for f in fits]), t([f.params.orient for f in fits]),
        t([f.params.transl for f in fits]) * scales, t([f.params.shape for f in fits]),
    )


def mesh_vertices(model: BodyModel, fits: list[PersonFit], world_metres_per_unit: float = 1.0) -> np.ndarray:
    """Vertices [N,V,3] of the fitted bodies in their frame's units (the world's, for calibrated frames)."""
    scales = np.array([fit_scale(f.calibrated, world_metres_per_unit) for f in fits])[:, None, None]
    with torch.no_grad():
        metric = model(params_of(fits, model.dtype, world_metres_per_unit), "full").vertices.double().numpy()
    return metric / scales


def obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    buf = io.StringIO()
    np.savetxt(buf, vertices, fmt="v %.5f %.5f %.5f")
    faces = np.asarray(faces, dtype=np.int64)
    np.savetxt(buf, faces + 1, fmt="f " + " ".join(["%d"] * faces.shape[1]))
    return buf.getvalue().encode()


def glb_bytes(vertices: np.ndarray, faces: np.ndarray, world_to_file: np.ndarray | None = None,
              extras: dict | None = None) -> bytes:
    """Binary glTF of one body, smooth-shaded (per-vertex normals), its vertices moved by `world_to_file`
    (`viewer_frame`; None: as given)."""
    v = np.asarray(vertices, dtype=np.float64)
    if world_to_file is not None:
        v = v @ world_to_file[:3, :3].T + world_to_file[:3, 3]
    return glb.glb_bytes(v, faces, normals=glb.vertex_normals(v, faces), name="body", extras=extras)


@dataclass
class ViewerFrame:
    """glTF's frame for this run's files: `world_to_file` (4x4 similarity) and what the files say about it."""

    world_to_file: np.ndarray
    extras: dict


def viewer_frame(cameras: CamerasFile, scale: WorldScale | None) -> ViewerFrame:
    """+Y up (the cameras' mean up), in metres where humans.json's `world_scale` measured or was given the scale,
    else in SfM units (an `assumed` scale is no measurement)."""
    known = scale is not None and scale.source != "assumed"
    to_file = gltf_from_world(cameras, scale.metres_per_unit if known else None)
    return ViewerFrame(to_file, viewer_mesh_extras(to_file, scale.source if known else None))


# Vertex colours of the scene GLB (uint8 RGB).
SET_COLOR = (190, 186, 178)
CAMERA_COLOR = (70, 130, 230)
CHOSEN_CAMERA_COLOR = (250, 150, 30)
PERSON_COLORS = ((220, 60, 60), (60, 170, 80), (150, 80, 200), (230, 200, 40), (40, 190, 200), (230, 110, 170))


def frustum(K: np.ndarray, c2w_opencv: np.ndarray, width: int, height: int, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera's viewing pyramid as a closed mesh: apex at its centre, base the image rectangle at `depth` (world
    units) in front; world vertices [5,3], outward triangles [6,3]."""
    corners_px = np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])
    rays = np.c_[(corners_px - K[:2, 2]) / np.diag(K)[:2], np.ones(4)] * depth
    cam = np.vstack([np.zeros(3), rays])
    world = cam @ c2w_opencv[:3, :3].T + c2w_opencv[:3, 3]
    faces = np.array([[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4], [1, 2, 3], [1, 3, 4]])
    return world, faces


def default_scene_frame(doc: HumansFile) -> str:
    """The calibrated frame with the most fitted people (the first in time among equals)."""
    candidates = [f for f in doc.frames if f.calibrated and f.people]
    if not candidates:
        raise InputError("no frame with a registered camera has a fitted person: there is no scene to show")
    return max(candidates, key=lambda f: len(f.people)).image_name


def scene_frame(doc: HumansFile, cameras: CamerasFile, frame: str) -> FrameHumans:
    """`frame` of humans.json; InputError where it is not there or has no registered camera."""
    fh = doc.frame(frame)
    if fh is None:
        raise InputError(f"frame {frame!r} is not in humans.json (its first frames: "
                         f"{[f.image_name for f in doc.frames[:3]]})")
    cam = cameras.by_name().get(frame)
    if not fh.calibrated or cam is None or not cam.registered:
        raise InputError(f"frame {frame!r} has no registered camera: its people are not placed in the set")
    return fh


def scene_glb(cameras: CamerasFile, doc: HumansFile, frame: str, model: BodyModel,
              set_mesh: tuple[np.ndarray, np.ndarray] | None, set_source: str | None = None) -> bytes:
    """One GLB of the set (`set_mesh`: world vertices and faces, e.g. nerf/mesh.ply; None: none made; `set_source`
    says which, into the scene's extras), every registered camera (a frustum mesh and a glTF camera node each;
    `frame`'s first and coloured apart) and the people of `frame`, in the viewer frame (`viewer_frame`)."""
    fh = scene_frame(doc, cameras, frame)
    view = viewer_frame(cameras, doc.world_scale)
    to_file = view.world_to_file
    move = lambda v: np.asarray(v, dtype=np.float64) @ to_file[:3, :3].T + to_file[:3, 3]  # noqa: E731
    meshes: list[glb.GlbMesh] = []
    if set_mesh is not None:
        v, f = move(set_mesh[0]), np.asarray(set_mesh[1])
        meshes.append(glb.GlbMesh(v, f, glb.vertex_normals(v, f), np.tile(np.uint8(SET_COLOR), (len(v), 1)), "set"))

    regs = sorted(cameras.registered(), key=lambda c: c.image_name != frame)  # the chosen frame's camera first
    centres = np.stack([c.c2w()[:3, 3] for c in regs])
    extent = np.ptp(np.vstack([centres, set_mesh[0]]) if set_mesh is not None else centres, axis=0).max()
    depth = 0.04 * float(extent) if extent > 0 else 0.1
    glb_cameras = []
    for c in regs:
        v, f = frustum(c.K(), c.c2w(), c.width, c.height, depth)
        color = CHOSEN_CAMERA_COLOR if c.image_name == frame else CAMERA_COLOR
        meshes.append(glb.GlbMesh(move(v), f, colors=np.tile(np.uint8(color), (5, 1)), name=f"frustum {c.image_name}"))
        glb_cameras.append(glb.GlbCamera(viewer_c2w(to_file, c.c2w()), yfov=2 * np.arctan(c.height / 2 / c.K()[1, 1]),
                                         aspect=c.width / c.height, name=c.image_name))

    people = []
    if fh.people:
        verts = mesh_vertices(model, fh.people, metres_per_unit(doc.world_scale))
        for fit, v in zip(fh.people, verts):
            v = move(v)
            name = f"person {fit.track_id}"
            color = np.uint8(PERSON_COLORS[fit.track_id % len(PERSON_COLORS)])
            meshes.append(glb.GlbMesh(v, model.faces, glb.vertex_normals(v, model.faces),
                                      np.tile(color, (len(v), 1)), name))
            people.append({"node": name, "track_id": fit.track_id, "detection": fit.detection, "method": fit.method,
                           "height_m": fit.height_m})
    set_note = set_source or ("supplied" if set_mesh is not None else "none")
    extras = {**view.extras, "frame_name": frame, "set": set_note, "people": people, "cameras": len(regs)}
    return glb.scene_glb_bytes(meshes, glb_cameras, extras)


# An uncalibrated frame's fits live in its own camera frame (OpenCV axes): shown as that camera sees them, +Y up.
CAMERA_TO_GLTF = np.diag([1.0, -1.0, -1.0, 1.0])


def body_files(stem: str, vertices: np.ndarray, faces: np.ndarray, fit: PersonFit, view: ViewerFrame | None,
               mesh_format: str) -> dict[str, bytes]:
    """The files of one fitted body under `stem` (key without suffix): `.obj` in its frame's coordinates, or
    `.glb` in the viewer frame (`view`; a registered camera is needed for one) and `_colmap.glb` in the SfM world."""
    if mesh_format == "obj":
        return {stem + ".obj": obj_bytes(vertices, faces)}
    files = {stem + "_colmap.glb": glb_bytes(vertices, faces, extras=viewer_mesh_extras(None))}
    if not fit.calibrated:
        extras = {"frame": "the frame's own camera (no registered camera): OpenGL axes, +Y up in the image",
                  "unit": "m", "world_from_file": CAMERA_TO_GLTF.tolist()}
        files[stem + ".glb"] = glb_bytes(vertices, faces, CAMERA_TO_GLTF, extras)
    elif view is not None:
        files[stem + ".glb"] = glb_bytes(vertices, faces, view.world_to_file, view.extras)
    return files


def set_mesh_from_store(store: ObjectStore, work_dir: Path, grid: DensityGrid | None = None
                        ) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
    """(the set's surface in the world, where it came from): nerf/mesh.ply where the nerf stage made it, else
    marching cubes on the density grid (`grid` where the caller has already read it, else nerf/density_grid.npz;
    needs scikit-image), else none."""
    if store.exists(keys.NERF_MESH):
        return read_mesh_ply(store.get_file(keys.NERF_MESH, Path(work_dir) / "set_mesh.ply")), keys.NERF_MESH
    if grid is not None or store.exists(keys.NERF_DENSITY_GRID):
        try:
            if grid is None:
                grid = DensityGrid.load(store.get_file(keys.NERF_DENSITY_GRID, Path(work_dir) / "set_grid.npz"))
            return mesh_surface(grid), keys.NERF_DENSITY_GRID
        except Sitcoms3dError as exc:
            return None, f"none: {exc.message}"
    return None, "none: the nerf stage made neither nerf/mesh.ply nor nerf/density_grid.npz"


def scene_glb_from_store(store: ObjectStore, model: BodyModel, doc: HumansFile, cameras: CamerasFile, work_dir: Path,
                         frame: str | None = None, grid: DensityGrid | None = None) -> bytes:
    """`scene_glb` of `frame` (default: `default_scene_frame`) with the set found in the store (`grid`: its density
    grid, already read)."""
    frame = frame or default_scene_frame(doc)
    set_mesh, source = set_mesh_from_store(store, work_dir, grid)
    return scene_glb(cameras, doc, frame, model, set_mesh, source)


BODY_MODEL_OPTION = {"AnnyBody": "anny", "SmplBody": "smpl"}  # humans.json's body_model -> the stage's option


def body_model_option(body_model: str) -> str:
    """The humans stage's `body_model` option that made a humans.json whose `body_model` is this (to rebuild it)."""
    if body_model not in BODY_MODEL_OPTION:
        raise InputError(f"humans.json was made with an unknown body model {body_model!r}")
    return BODY_MODEL_OPTION[body_model]
