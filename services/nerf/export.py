"""Exports of a trained model: the static density grid (occupancy proxy for body fitting), views, a mesh, an
orbit video.

`density_grid.npz`:
    sigma          float32 [X, Y, Z], static density at voxel centres, per WORLD unit of length,
                   indexed sigma[i, j, k] with i along world x, j along world y, k along world z
    world_to_grid  4x4: world point -> continuous voxel index (i, j, k); voxel centres are integers
    grid_to_world  4x4: its inverse
(the file format and its sampler live in shared/geometry/density_grid.py)
The opacity of a segment of length L (world units) through density σ is 1 - exp(-σ L).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from services.nerf.data import RayDataset, camera_rays
from services.nerf.models import NerfModel, evaluating
from services.nerf.renderer import render_chunked
from shared.contracts.cameras import CamerasFile
from shared.contracts.scene import SceneBox
from shared.errors import InputError, StageNotAvailable
from shared.geometry.conventions import look_at, mean_camera_up, opencv_to_opengl_c2w, rotation_taking
from shared.geometry.density_grid import DensityGrid
from shared.geometry.glb import glb_bytes, vertex_normals

DENSITY_GRID_FILE = "density_grid.npz"


def grid_transforms(box: SceneBox, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """world_to_grid and grid_to_world for voxels tiling `box`; voxel (i,j,k)'s centre is an integer index."""
    lo = np.asarray(box.aabb_min)
    vs = (np.asarray(box.aabb_max) - lo) / np.asarray(shape)
    g2w = np.eye(4)
    g2w[:3, :3] = np.diag(vs)
    g2w[:3, 3] = lo + 0.5 * vs
    return np.linalg.inv(g2w), g2w


@torch.no_grad()
def density_grid(model: NerfModel, resolution: int | tuple[int, int, int] = 128, chunk: int = 1 << 16) -> DensityGrid:
    """Static σ of the model at voxel centres over its scene box, in world units."""
    shape = (resolution,) * 3 if isinstance(resolution, int) else tuple(resolution)
    if min(shape) < 2:
        raise InputError("density grid resolution must be at least 2")
    box = model.scene_box
    w2g, g2w = grid_transforms(box, shape)  # type: ignore[arg-type]
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    world = idx @ g2w[:3, :3].T + g2w[:3, 3]
    device = next(model.parameters()).device
    pts = torch.as_tensor(box.world_to_model(world), dtype=torch.float32, device=device)
    with evaluating(model):
        sigma = torch.cat([model.static_density(c) for c in pts.split(chunk)]).float().cpu().numpy()
    # σ is per model unit; a world length is `scale` model lengths shorter.
    sigma = (sigma / box.scale).reshape(shape).astype(np.float32)
    return DensityGrid.create(sigma, w2g, g2w)


def export_density_grid(model: NerfModel, out_dir: Path, resolution: int = 128) -> Path:
    path = Path(out_dir) / DENSITY_GRID_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    density_grid(model, resolution).save(path)
    return path


@dataclass
class CameraRender:
    rgb: np.ndarray  # uint8 [H, W, 3], static colour over black
    depth: np.ndarray  # float32 [H, W] z-depth in world units, 0 where the static opacity is below 0.5


def appearance_of(model: NerfModel, image_index: int | None) -> torch.Tensor | None:
    """The appearance embedding of a trained image (its index in the checkpoint's image_names), or the mean."""
    emb = model.appearance_embedding()
    if image_index is None or emb is None:
        return model.mean_appearance()
    return emb.weight.detach()[image_index]


@torch.no_grad()
def render_camera(model: NerfModel, K: np.ndarray | torch.Tensor, c2w: np.ndarray | torch.Tensor, width: int,
                  height: int, appearance: torch.Tensor | None = None, chunk: int = 2048) -> CameraRender:
    """Static render of one pinhole camera (OpenCV axes, world units) with `appearance` (default: the mean).
    `chunk` rays at a time: a first segment of 2,048 rays x 32 steps is ~65k samples, whose density pass ran ~15 %
    faster per sample than the 262k of 8,192 rays (the tables' gathers stay nearer the caches)."""
    device = next(model.parameters()).device
    rays = camera_rays(K, c2w, width, height, model.scene_box, device)
    app = model.mean_appearance() if appearance is None else appearance.to(device)
    with evaluating(model):
        out = render_chunked(lambda sl: model(rays.slice(sl), appearance=app, with_transient=False), len(rays), chunk)
    rgb = (out.rgb_static.clamp(0, 1).view(height, width, 3).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    cam_z = torch.as_tensor(np.asarray(c2w, dtype=np.float32) if isinstance(c2w, np.ndarray) else c2w,
                            dtype=torch.float32, device=device)[:3, 2]
    zdepth = (out.depth * (rays.dirs @ cam_z) * model.scene_box.scale).view(height, width).cpu().numpy()
    opaque = out.accumulation_static.view(height, width).cpu().numpy() > 0.5
    return CameraRender(rgb=rgb, depth=np.where(opaque, zdepth, 0.0).astype(np.float32))


def depth_png16(depth: np.ndarray, scale: float = 1000.0) -> np.ndarray:
    """uint16 image of depth × scale (world units → mm by default), clipped to 65535; 0 stays "no surface"."""
    return np.clip(np.asarray(depth) * scale + 0.5, 0, 65535).astype(np.uint16)


def render_views(
    model: NerfModel,
    data: RayDataset,
    out_dir: Path,
    appearance: dict[str, torch.Tensor] | None = None,
    chunk: int = 2048,
    depth_png_scale: float = 1000.0,
) -> list[Path]:
    """Static RGB PNG, 16-bit z-depth PNG (world units × `depth_png_scale`) and float depth .npy per image."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for i, name in enumerate(data.names):
        h, w = data.sizes[i]
        view = render_camera(model, data.K[i], data.c2w[i], w, h, (appearance or {}).get(name), chunk)
        stem = Path(name).stem
        cv2.imwrite(str(out_dir / f"{stem}_rgb.png"), cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out_dir / f"{stem}_depth.png"), depth_png16(view.depth, depth_png_scale))
        np.save(out_dir / f"{stem}_depth.npy", view.depth)
        written += [out_dir / f"{stem}_rgb.png", out_dir / f"{stem}_depth.png"]
    return written


def orbit_target(cameras: CamerasFile, fallback: np.ndarray) -> np.ndarray:
    """The point nearest (least squares) to every registered camera's optical axis; `fallback` steadies the
    solve where the axes are (near) parallel."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for f in cameras.registered():
        c2w = f.c2w()
        d = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c2w[:3, 3]
    eps = 1e-6 * max(np.trace(A), 1e-12)
    return np.linalg.solve(A + eps * np.eye(3), b + eps * np.asarray(fallback, dtype=float))


def orbit_path(cameras: CamerasFile, target: np.ndarray, frames: int, full_turn_above_deg: float = 270.0,
               min_sweep_deg: float = 30.0) -> list[np.ndarray]:
    """Smooth closed path of OpenCV camtoworlds around `target` at the cameras' mean height and distance.

    Up is the cameras' mean up (-y). Where the cameras surround the target (their azimuths leave no gap wider
    than 360° - `full_turn_above_deg`) the path turns once around it; else it sweeps the azimuths the cameras
    cover and back (cosine easing), so it stays where the set was filmed from.
    """
    regs = cameras.registered()
    if not regs:
        raise InputError("an orbit needs at least one registered camera")
    c2ws = np.stack([f.c2w() for f in regs])
    up = mean_camera_up(c2ws)
    offsets = c2ws[:, :3, 3] - target
    heights = offsets @ up
    flat = offsets - heights[:, None] * up
    radius = float(np.mean(np.linalg.norm(flat, axis=1)))
    e1 = flat[np.argmax(np.linalg.norm(flat, axis=1))]
    if radius < 1e-9 or np.linalg.norm(e1) < 1e-9:
        raise InputError("the cameras sit on the vertical through their target: no orbit around it")
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    az = np.sort(np.mod(np.arctan2(flat @ e2, flat @ e1), 2 * np.pi))
    gaps = np.diff(np.concatenate([az, [az[0] + 2 * np.pi]]))
    widest = int(np.argmax(gaps))
    start = az[(widest + 1) % len(az)]
    sweep = 2 * np.pi - gaps[widest]
    t = np.arange(frames) / frames
    if np.degrees(sweep) >= full_turn_above_deg:
        angles = start + 2 * np.pi * t
    else:
        sweep = max(sweep, np.radians(min_sweep_deg))
        middle = start + (2 * np.pi - gaps[widest]) / 2
        angles = middle + sweep / 2 * -np.cos(2 * np.pi * t)
    height = float(np.mean(heights))
    eyes = [target + height * up + radius * (np.cos(a) * e1 + np.sin(a) * e2) for a in angles]
    return [look_at(eye, target, up=up) for eye in eyes]


def orbit_intrinsics(cameras: CamerasFile, width: int) -> tuple[np.ndarray, int]:
    """K of the median registered camera scaled to `width` (height even, for video codecs), and the height."""
    regs = cameras.registered()
    fx = float(np.median([f.K()[0, 0] / f.width for f in regs])) * width
    fy = float(np.median([f.K()[1, 1] / f.width for f in regs])) * width
    height = max(2, 2 * round(width * float(np.median([f.height / f.width for f in regs])) / 2))
    K = np.array([[fx, 0.0, width / 2], [0.0, fy, height / 2], [0.0, 0.0, 1.0]])  # centre, COLMAP pixel convention
    return K, height


def h264_writer(path: Path, width: int, height: int, fps: float):
    """A started imageio-ffmpeg generator writing browser-playable MP4: H.264 (libx264), yuv420p, moov atom
    first (+faststart, so playback starts before the whole file arrives). Send it RGB uint8 [height, width, 3]."""
    try:
        import imageio_ffmpeg  # type: ignore[import-not-found]
    except ImportError as exc:
        raise StageNotAvailable("the orbit video needs imageio-ffmpeg (pip install imageio-ffmpeg)") from exc
    if width % 2 or height % 2:
        raise InputError(f"H.264 in yuv420p needs even dimensions, got {width}x{height}")
    writer = imageio_ffmpeg.write_frames(
        str(path), (width, height), pix_fmt_in="rgb24", pix_fmt_out="yuv420p", fps=fps, codec="libx264",
        quality=None, macro_block_size=2, output_params=["-movflags", "+faststart", "-crf", "20"],
        ffmpeg_log_level="error")
    writer.send(None)  # start ffmpeg
    return writer


# (K, c2w, width, height) -> RGB uint8 [height, width, 3]: one frame of an orbit video.
FrameRenderer = Callable[[np.ndarray, np.ndarray, int, int], np.ndarray]


def orbit_video(render_frame: FrameRenderer, cameras: CamerasFile, target: np.ndarray, out_path: Path,
                frames: int = 48, width: int = 320, fps: float = 24.0,
                on_frame: Callable[[int, int], None] | None = None) -> Path:
    """MP4 (H.264, yuv420p: plays in browsers) of `render_frame` along `orbit_path` around `target`, with the
    median camera's intrinsics (`orbit_intrinsics`). `width` is rounded down to an even number (yuv420p).
    `on_frame(done, total)` is called after each frame (progress, cancellation)."""
    if frames < 2 or width < 16:
        raise InputError("an orbit video needs at least 2 frames and 16 pixels of width")
    width -= width % 2
    K, height = orbit_intrinsics(cameras, width)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    writer = h264_writer(out_path, width, height, fps)
    try:
        for i, c2w in enumerate(orbit_path(cameras, target, frames)):
            writer.send(np.ascontiguousarray(render_frame(K, c2w, width, height)))
            if on_frame is not None:
                on_frame(i + 1, frames)
    finally:
        writer.close()
    return out_path


def render_orbit_video(model: NerfModel, cameras: CamerasFile, out_path: Path, frames: int = 48, width: int = 320,
                       fps: float = 24.0, on_frame: Callable[[int, int], None] | None = None) -> Path:
    """`orbit_video` of the static set (mean appearance) around the point the cameras look at."""
    return orbit_video(lambda K, c2w, w, h: render_camera(model, K, c2w, w, h).rgb, cameras,
                       orbit_target(cameras, model.scene_box.center), out_path, frames, width, fps, on_frame)


def mesh_surface(grid: DensityGrid, level: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface of the density grid: world vertices [V, 3] float32, faces [F, 3]. Needs scikit-image.

    `level` defaults to the density at which one voxel of material is 50 % opaque.
    """
    try:
        from skimage.measure import marching_cubes  # type: ignore[import-not-found]
    except ImportError as exc:
        raise StageNotAvailable(
            "mesh export needs scikit-image (pip install scikit-image); the density grid export works without it"
        ) from exc
    if level is None:
        level = grid.opacity_level(0.5)
    if not (grid.sigma.min() < level < grid.sigma.max()):
        raise InputError(f"mesh level {level:.3g} is outside the density range of the grid: nothing to mesh")
    verts, faces, _, _ = marching_cubes(grid.sigma, level=level)
    return grid.index_to_world(verts).astype(np.float32), faces


def gltf_from_world(cameras: CamerasFile, metres_per_unit: float | None = None) -> np.ndarray:
    """4x4 taking the world (COLMAP's, or the supplied cameras') to glTF's frame: the cameras' mean up vector
    turned onto +Y by the smallest rotation, then lengths times `metres_per_unit` where the world's metric scale is
    known (the file is in metres), else none (the file is in world units)."""
    m = np.eye(4)
    m[:3, :3] = rotation_taking(mean_camera_up(np.stack([f.c2w() for f in cameras.registered()])), [0.0, 1.0, 0.0])
    if metres_per_unit is not None:
        if not (np.isfinite(metres_per_unit) and metres_per_unit > 0):
            raise InputError(f"metres_per_unit must be a positive number, got {metres_per_unit}")
        m[:3, :3] *= metres_per_unit
    return m


def viewer_c2w(world_to_file: np.ndarray, c2w_opencv: np.ndarray) -> np.ndarray:
    """A camera's rigid camtoworld in a file of `world_to_file` (`gltf_from_world`), in glTF's camera axes
    (OpenGL's: looks down -Z, +Y up): its rotation loses the file's scale, its centre moves with the points."""
    scale = float(np.cbrt(np.linalg.det(world_to_file[:3, :3])))
    out = opencv_to_opengl_c2w(np.asarray(c2w_opencv, dtype=float))
    out[:3, :3] = world_to_file[:3, :3] @ out[:3, :3] / scale
    out[:3, 3] = world_to_file[:3, :3] @ out[:3, 3] + world_to_file[:3, 3]
    return out


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, world_to_file: np.ndarray | None = None,
               extras: dict | None = None) -> Path:
    """A mesh as binary PLY or (suffix .glb) GLB with normals; a GLB's vertices are moved by `world_to_file`
    (4x4 rigid, default none) and carry `extras` on their scene."""
    path = Path(path)
    if path.suffix == ".glb":
        path.parent.mkdir(parents=True, exist_ok=True)
        if world_to_file is not None:
            vertices = (vertices @ world_to_file[:3, :3].T + world_to_file[:3, 3]).astype(np.float32)
        path.write_bytes(glb_bytes(vertices, faces.astype(np.uint32), vertex_normals(vertices, faces), name="scene",
                                   extras=extras))
    else:
        write_ply(path, vertices, faces.astype(np.int32))
    return path


def viewer_mesh_extras(world_to_file: np.ndarray | None, scale_source: str | None = None) -> dict:
    """What a mesh GLB states about itself: its frame, unit, and the way back to the pipeline's world
    (cameras.json's SfM world; `world_to_file` None: the file is in that world). `scale_source` names where a
    metric scale in `world_to_file` came from (humans.json's world_scale.source); None: no scale was applied."""
    back = np.eye(4) if world_to_file is None else np.linalg.inv(world_to_file)
    extras = {"frame": "SfM world of cameras.json (COLMAP axes)" if world_to_file is None else
              "+Y up (the cameras' mean up), origin of the SfM world", "world_from_file": back.tolist()}
    if world_to_file is not None and scale_source is not None:
        metres = float(np.cbrt(np.linalg.det(world_to_file[:3, :3])))
        return {**extras, "unit": "m", "metres_per_world_unit": metres, "scale_source": scale_source}
    return {**extras, "unit": "sfm", "unit_note": "SfM units: no metric scale is known for this reconstruction"}


def export_mesh(grid: DensityGrid, path: Path, level: float | None = None) -> Path:
    """The density grid's surface (`mesh_surface`) written to `path` (`write_mesh`)."""
    return write_mesh(path, *mesh_surface(grid, level))


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rec = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["idx"] = faces
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertices.astype("<f4").tobytes())
        fh.write(face_rec.tobytes())


def read_mesh_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float32, faces [F, 3] int64) of a mesh `write_ply` wrote (nerf/mesh.ply)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").split("\n")
    counts = {line.split()[1]: int(line.split()[2]) for line in header if line.startswith("element ")}
    if "format binary_little_endian 1.0" not in header or set(counts) != {"vertex", "face"}:
        raise InputError(f"{path} is not a mesh written by this project (binary PLY of vertices and triangles)")
    n_vertex, n_face = counts["vertex"], counts["face"]
    vertices = np.frombuffer(data, "<f4", 3 * n_vertex, end).reshape(n_vertex, 3)
    face_rec = np.frombuffer(data, [("n", "u1"), ("idx", "<i4", (3,))], n_face, end + 12 * n_vertex)
    if n_face and not (face_rec["n"] == 3).all():
        raise InputError(f"{path} has faces that are not triangles")
    return vertices.copy(), face_rec["idx"].astype(np.int64)
