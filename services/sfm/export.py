"""Writers for what the SfM stage produces: our cameras.json and the formats existing tools open."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np

from services.sfm.colmap import ColmapResult, ImageResult
from shared.contracts.cameras import CamerasFile, CameraFrame, LensDistortion
from shared.contracts.frames import FrameIndex, release_image_name, release_names
from shared.errors import InputError
from shared.geometry.conventions import (c2w_from_cam_from_world, mean_camera_up, opencv_to_opengl_c2w,
                                         rotation_taking)


def cameras_from_result(result: ColmapResult, index: FrameIndex) -> CamerasFile:
    return cameras_from_images(result.images, index)


def cameras_from_images(images: list[ImageResult], index: FrameIndex) -> CamerasFile:
    by_name = {im.name: im for im in images}
    frames = []
    for rec in index.frames:
        im = by_name.get(rec.image_name)
        registered = bool(im and im.registered)
        frames.append(CameraFrame(
            image_name=rec.image_name, width=rec.width, height=rec.height,
            intrinsics=im.intrinsics if registered else None,
            camtoworld=c2w_from_cam_from_world(np.asarray(im.cam_from_world)).tolist() if registered else None,
            distortion=LensDistortion(k1=im.radial_k1) if registered and im.radial_k1 is not None else None,
            registered=registered, shot=rec.shot, time_s=rec.time_s,
            reprojection_error_px=im.reprojection_error_px if registered else None,
        ))
    return CamerasFile(frames=frames)


def robust_bbox(points: np.ndarray, percentile: float = 1.0) -> np.ndarray:
    """2x3 [min, max] of the points between the given lower/upper percentiles (drops stray points)."""
    if len(points) == 0:
        raise ValueError("no points to bound")
    return np.stack([np.percentile(points, percentile, axis=0), np.percentile(points, 100 - percentile, axis=0)])


def float32_values(m: np.ndarray) -> list:
    """Nested lists of the float32 nearest each entry: the release's loaders read float32, and compare equal."""
    return np.asarray(m, dtype=np.float32).astype(float).tolist()


def sitcoms3d_release(cameras: CamerasFile, points: np.ndarray) -> dict:
    """cameras.json of the sitcoms3D data release: NeRF cameras = (point_cloud_transform @ COLMAP cameras) / scale.

    Their camtoworld is in OpenGL axes (right, up, back), their world gravity-aligned with +y up. Ours rotates
    the cameras' mean up vector onto +y (the smallest such rotation) about the sparse cloud's median.
    scale_factor makes the bounding box diagonal 5, as theirs does ("farthest distance is 5"). Matrices are
    float32 values (the release's loaders read float32). Each frame keeps its own intrinsics.
    """
    reg = cameras.registered()
    names = release_names(f.image_name for f in reg)
    centres = np.array([f.c2w()[:3, 3] for f in reg])
    cloud = points if len(points) >= 10 else centres
    centre = np.median(cloud, axis=0)
    rot = rotation_taking(mean_camera_up(np.stack([f.c2w() for f in reg])), np.array([0.0, 1.0, 0.0]))
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = -rot @ centre
    moved_cloud = cloud @ rot.T + transform[:3, 3]
    moved_centres = centres @ rot.T + transform[:3, 3]
    box = robust_bbox(moved_cloud)
    box = np.stack([np.minimum(box[0], moved_centres.min(0)), np.maximum(box[1], moved_centres.max(0))])
    scale = float(np.linalg.norm(box[1] - box[0]) / 5.0) or 1.0
    frames = []
    for f in reg:
        c2w = transform @ opencv_to_opengl_c2w(f.c2w())
        c2w[:3, 3] /= scale
        frame = {"image_name": names[f.image_name], "intrinsics": float32_values(f.K()),
                 "camtoworld": float32_values(c2w)}
        if f.dist_coeffs() is not None:  # not a field of the release (pinhole): an extra its loaders skip
            frame["distortion"] = float32_values(f.dist_coeffs())
        frames.append(frame)
    return {"bbox": float32_values(box / scale), "point_cloud_transform": float32_values(transform),
            "scale_factor": float(np.float32(scale)), "frames": frames}


# The release folder as its own loader (sitcoms3D/nerf/datasets/sitcom3D.py, Sitcom3DDataset) and nerfstudio's
# Sitcoms3D parser (nerfstudio/data/dataparsers/sitcoms3d_dataparser.py) read it. The loader opens images/<name> and
# segmentations/thing/<name minus its 4-character suffix>.png, resizing the segmentation to int(2 cx) x int(2 cy)
# (width_height_from_intr), which the image must then be, pixel for pixel. nerfstudio opens images_<f>/<name>
# (images/ for f = 1) and, with include_semantics, the same path with images_<f> -> segmentations_<f>/thing and
# .jpg -> .png; its camera is int(2 cx) x int(2 cy) scaled by 1 / f rounding down, and it asserts the image is that.
# Segmentation pixels index panoptic_classes.json's "thing" list: 0 "thing" (no thing), 1 "person", which both
# ignore (the loader: `panoptic == 1` is a person; nerfstudio: mask_classes ["person"]).
RELEASE_DOWNSCALE = 4
RELEASE_FACTORS = (1, RELEASE_DOWNSCALE)
RELEASE_PANOPTIC_CLASSES = {"stuff": ["stuff"], "stuff_colors": [[0, 0, 0]],
                            "thing": ["thing", "person"], "thing_colors": [[0, 0, 0], [220, 20, 60]]}
RELEASE_PERSON = 1


def release_folders(factor: int) -> tuple[str, str]:
    """The image and segmentation folders of a downscale factor (nerfstudio's downscale_suffix)."""
    suffix = f"_{factor}" if factor != 1 else ""
    return f"images{suffix}", f"segmentations{suffix}"


def release_canvas_size(frame: CameraFrame) -> tuple[int, int]:
    """(width, height) both consumers take a frame's full-resolution image to have: int(2 cx), int(2 cy)."""
    k = frame.K()
    return int(2 * k[0, 2]), int(2 * k[1, 2])


def release_downscaled_size(frame: CameraFrame, factor: int) -> tuple[int, int]:
    """(width, height) of a frame's image under images_<factor>/: nerfstudio's Cameras.rescale_output_resolution
    of the canvas size by 1 / factor, rounding down."""
    width, height = release_canvas_size(frame)
    return int(width * (1.0 / factor)), int(height * (1.0 / factor))


def release_segmentation_names(release_name: str) -> set[str]:
    """The names under segmentations*/thing/ the two consumers derive from an image's release name (nerfstudio:
    .jpg -> .png; the release's loader: the last 4 characters -> .png); one name for .jpg and .png frames."""
    return {release_name.replace(".jpg", ".png"), release_name[:-4] + ".png"}


def on_canvas(image: np.ndarray, size: tuple[int, int], fill: int) -> np.ndarray:
    """`image` on a canvas of `size` (width, height) with unchanged pixel coordinates, so the frame's intrinsics still
    hold: cut at the right and bottom, or padded there with `fill`, where the canvas (2 cx, 2 cy) differs."""
    width, height = size
    out = np.full((height, width, *image.shape[2:]), fill, image.dtype)
    h, w = min(height, image.shape[0]), min(width, image.shape[1])
    out[:h, :w] = image[:h, :w]
    return out


def release_canvas(image: np.ndarray, person: np.ndarray | None, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    """A frame's image and its "thing" segmentation on the release canvas (2 cx, 2 cy: `on_canvas`), once for every
    factor: 1 = person, from our 255 = person masks (0 where a frame has none); padding is labelled a person, so both
    consumers ignore it."""
    size = release_canvas_size(frame)
    thing = np.zeros(image.shape[:2], np.uint8) if person is None else np.where(person > 127, RELEASE_PERSON, 0)
    return on_canvas(image, size, 0), on_canvas(thing.astype(np.uint8), size, RELEASE_PERSON)


def release_frame_images(canvas_rgb: np.ndarray, canvas_seg: np.ndarray, frame: CameraFrame, factor: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The image and segmentation of `release_canvas` for the folders of `factor`: each pixel the mean of a
    factor x factor block of the canvas (nerfstudio scales the intrinsics by exactly 1 / factor), a person where any
    pixel of the block is one."""
    import cv2

    width, height = release_downscaled_size(frame, factor)
    if min(width, height) < 1:
        raise InputError(f"{frame.image_name}: its principal point ({frame.K()[0, 2]:.1f}, {frame.K()[1, 2]:.1f}) "
                         f"gives no image at 1/{factor} size")
    rgb, seg = canvas_rgb[:height * factor, :width * factor], canvas_seg[:height * factor, :width * factor]
    if factor == 1:
        return rgb, seg
    rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    return rgb, seg.reshape(height, factor, width, factor).max(axis=(1, 3))


def write_release_images(cameras: CamerasFile, mask_names: dict[str, str | None], frames_dir: Path,
                         masks_dir: Path, out_dir: Path, factors: tuple[int, ...] = RELEASE_FACTORS) -> Path:
    """images/ and segmentations/thing/ (full resolution), images_<f>/ and segmentations_<f>/thing/ for the other
    factors (`release_canvas`, then `release_frame_images` per factor) and
    panoptic_classes.json of the release folder, for every registered frame. A full-resolution image whose canvas
    is the frame itself is the frame's file, copied."""
    import cv2

    from services.ingest.frames import IMREAD_FLAGS  # pixels as stored (no EXIF turn), as SfM saw them

    out_dir = Path(out_dir)
    names = release_names(f.image_name for f in cameras.registered())
    # a frame written again keeps full-resolution colour: at a quarter size, chroma subsampling smears it
    jpeg = [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    for f in cameras.registered():
        source = Path(frames_dir) / f.image_name
        image = cv2.imread(str(source), IMREAD_FLAGS)
        if image is None:
            raise InputError(f"frame {f.image_name} could not be read for the release's images")
        mask_name = mask_names.get(f.image_name)
        person = cv2.imread(str(Path(masks_dir) / mask_name), cv2.IMREAD_GRAYSCALE) if mask_name else None
        if person is not None and person.shape != image.shape[:2]:
            person = cv2.resize(person, image.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        canvas_rgb, canvas_seg = release_canvas(image, person, f)
        for factor in factors:
            images_dir, segmentations_dir = release_folders(factor)
            rgb, seg = release_frame_images(canvas_rgb, canvas_seg, f, factor)
            dest = out_dir / images_dir / names[f.image_name]
            dest.parent.mkdir(parents=True, exist_ok=True)
            if factor == 1 and rgb.shape == image.shape:
                shutil.copyfile(source, dest)
            elif not cv2.imwrite(str(dest), rgb, jpeg):
                raise OSError(f"could not write {dest}")
            png = cv2.imencode(".png", seg)[1].tobytes()  # PNG under either name (PIL reads the content)
            for seg_name in release_segmentation_names(names[f.image_name]):
                seg_dest = out_dir / segmentations_dir / "thing" / seg_name
                seg_dest.parent.mkdir(parents=True, exist_ok=True)
                seg_dest.write_bytes(png)
    (out_dir / "panoptic_classes.json").write_text(json.dumps(RELEASE_PANOPTIC_CLASSES))
    return out_dir


# ns-process-data's world change for COLMAP models (nerfstudio/process_data/colmap_utils.py): (x, y, z) ->
# (x, z, -y), so COLMAP's y-down world becomes z-up. nerfstudio records it as `applied_transform`.
NERFSTUDIO_APPLIED_TRANSFORM = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0]])

# Keys under exports/: paths inside each transforms.json are relative to its own folder (nerfstudio and
# instant-ngp resolve them there); the frames stay where the ingest stage stored them.
FRAMES_FROM_EXPORT = "../../frames/"
NERFSTUDIO_MASKS_DIR = "masks/"  # exports/nerfstudio/masks/<image_name>.png, 0 = ignore (people)
NERFSTUDIO_POINTS_FILE = "sparse_pc.ply"  # exports/nerfstudio/sparse_pc.ply, in the transforms' world


def to_nerfstudio_world(c2w_opencv: np.ndarray) -> np.ndarray:
    """An OpenCV camtoworld (COLMAP world) as nerfstudio's transform_matrix: OpenGL axes, applied_transform world."""
    applied = np.eye(4)
    applied[:3] = NERFSTUDIO_APPLIED_TRANSFORM
    return applied @ opencv_to_opengl_c2w(c2w_opencv)


def nerfstudio_points(points: np.ndarray) -> np.ndarray:
    """COLMAP-world points in the world of `to_nerfstudio_world`."""
    return np.asarray(points, dtype=float) @ NERFSTUDIO_APPLIED_TRANSFORM[:, :3].T + NERFSTUDIO_APPLIED_TRANSFORM[:, 3]


def _intrinsics_fields(f: CameraFrame) -> dict:
    k = f.K()
    return {"fl_x": k[0, 0], "fl_y": k[1, 1], "cx": k[0, 2], "cy": k[1, 2], "w": f.width, "h": f.height}


def _distortion_fields(f: CameraFrame) -> dict:
    """OpenCV k1, k2, k3, p1, p2 under nerfstudio's / instant-ngp's names (all zero for a pinhole camera)."""
    d = f.distortion or LensDistortion()
    return {"k1": d.k1, "k2": d.k2, "k3": d.k3, "p1": d.p1, "p2": d.p2}


def nerfstudio_transforms(cameras: CamerasFile, with_masks: bool, with_points: bool) -> dict:
    """nerfstudio's transforms.json (its `nerfstudio-data` parser): OpenGL axes in ns-process-data's world,
    per-frame intrinsics (nerfstudio lets top-level intrinsics override every frame's, so there are none),
    each frame's OpenCV distortion on the frame, and at the top level too where every frame has the same one
    (a top-level coefficient makes nerfstudio ignore the frames'), `mask_path` per frame where `with_masks`,
    `ply_file_path` where `with_points`."""
    frames = []
    for f in cameras.registered():
        frame = {"file_path": FRAMES_FROM_EXPORT + f.image_name,
                 "transform_matrix": to_nerfstudio_world(f.c2w()).tolist(), **_intrinsics_fields(f),
                 **_distortion_fields(f)}
        if with_masks:
            frame["mask_path"] = NERFSTUDIO_MASKS_DIR + f"{f.image_name}.png"
        frames.append(frame)
    shared = {json_key: frames[0][json_key] for json_key in ("k1", "k2", "k3", "p1", "p2")} if frames else {}
    if any(fr[k] != v for fr in frames for k, v in shared.items()):
        shared = {}
    out = {"camera_model": "OPENCV", **shared, "applied_transform": NERFSTUDIO_APPLIED_TRANSFORM.tolist(),
           "frames": frames}
    if with_points:
        out["ply_file_path"] = NERFSTUDIO_POINTS_FILE
    return out


def instant_ngp_transforms(cameras: CamerasFile, aabb_scale: int = 16) -> dict:
    """instant-ngp's transforms.json: the nerfstudio frames plus the top-level camera instant-ngp needs
    (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, `k1` … `p2` of the median-focal registered camera); instant-ngp
    itself also reads the per-frame values kept on each frame."""
    reg = cameras.registered()
    if not reg:
        raise ValueError("instant-ngp needs at least one registered camera")
    median = sorted(reg, key=lambda f: f.K()[0, 0])[len(reg) // 2]
    out = nerfstudio_transforms(cameras, with_masks=False, with_points=False)
    return {**_intrinsics_fields(median), **_distortion_fields(median), "aabb_scale": aabb_scale, **out}


# COLMAP binary model (src/colmap/scene/reconstruction_io.cc): parameters per camera model id.
COLMAP_MODEL_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12}


def release_colmap_model(model_dir: Path, out_dir: Path) -> Path:
    """The COLMAP binary model in the release's layout: the release's loaders look a frame's camera up by its
    image id, so each image gets a camera of its own whose id is the image id (the parameters of the camera
    COLMAP gave it), and image names lose the `images/` prefix like cameras.json's. points3D.bin is copied."""
    model_dir, out_dir = Path(model_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data = (model_dir / "cameras.bin").read_bytes()
    cameras, pos = {}, 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        cam_id, model_id, width, height = struct.unpack_from("<iiQQ", data, pos)
        n = COLMAP_MODEL_PARAMS[model_id]
        cameras[cam_id] = data[pos + 4:pos + 24 + 8 * n]  # model, size, params: everything after the id
        pos += 24 + 8 * n
    data = (model_dir / "images.bin").read_bytes()
    images_out, cameras_out = [], []
    pos = 8
    count = struct.unpack_from("<Q", data, 0)[0]
    for _ in range(count):
        image_id = struct.unpack_from("<i", data, pos)[0]
        pose = data[pos + 4:pos + 60]  # qvec, tvec
        cam_id = struct.unpack_from("<i", data, pos + 60)[0]
        end = data.index(b"\0", pos + 64)
        name = data[pos + 64:end].decode()
        n_points = struct.unpack_from("<Q", data, end + 1)[0]
        points = data[end + 1:end + 9 + 24 * n_points]
        pos = end + 9 + 24 * n_points
        images_out.append(struct.pack("<i", image_id) + pose + struct.pack("<i", image_id)
                          + release_image_name(name).encode() + b"\0" + points)
        cameras_out.append(struct.pack("<i", image_id) + cameras[cam_id])
    (out_dir / "cameras.bin").write_bytes(struct.pack("<Q", len(cameras_out)) + b"".join(cameras_out))
    (out_dir / "images.bin").write_bytes(struct.pack("<Q", count) + b"".join(images_out))
    shutil.copyfile(model_dir / "points3D.bin", out_dir / "points3D.bin")
    return out_dir
