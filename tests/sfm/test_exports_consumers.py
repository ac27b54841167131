"""Each export handed to its consumer's parsing rules (taken from the consumer's source; named with its version).

The rules are re-applied here, not the consumers' code: nerfstudio does not install in reasonable time on this
machine (NOTES.md), so each checker below states which function of which release it follows.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path, PurePath

import cv2
import numpy as np
import pytest
from PIL import Image

from services.pipeline.embedded import run_embedded
from services.sfm.ply import read_ply_points
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.geometry.conventions import opengl_to_opencv_c2w


@pytest.fixture(scope="module")
def exported(synthetic_episode, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("exports")
    episode = root / "episode"
    shutil.copytree(synthetic_episode.root, episode, ignore=shutil.ignore_patterns("ground_truth"))
    out = root / "out"
    run_embedded(episode, out, ["sfm"], options={"preset": "quick"}, progress=False)
    return out


def project(K: np.ndarray, c2w_opencv: np.ndarray, points: np.ndarray) -> np.ndarray:
    cam = (points - c2w_opencv[:3, 3]) @ c2w_opencv[:3, :3]
    return (cam[:, :2] / cam[:, 2:]) * np.diag(K)[:2] + K[:2, 2]


def nerfstudio_data_parser(transforms: Path) -> dict:
    """nerfstudio 1.1.5, nerfstudio/data/dataparsers/nerfstudio_dataparser.py, Nerfstudio._generate_dataparser_outputs
    with downscale_factor 1: data_dir is the JSON's folder; file_path, mask_path and ply_file_path resolve
    against it; a top-level fl_x/fl_y/cx/cy/w/h replaces every frame's; mask_path on every frame or none; masks
    are read as one-channel images, `bool` of a pixel = keep (get_image_mask_tensor_from_path); the ply's points
    are in the transform_matrix world (_load_3D_points applies the same orientation transform to both)."""
    meta = json.loads(transforms.read_text())
    data_dir = transforms.parent
    frames = []
    for frame in meta["frames"]:
        fname = data_dir / PurePath(frame["file_path"])
        if not fname.exists():
            raise FileNotFoundError(fname)  # nerfstudio opens the first one to pick a downscale factor
        intr = {key: float(meta[key]) if key in meta else float(frame[key]) for key in ("fl_x", "fl_y", "cx", "cy")}
        size = {key: int(meta[key]) if key in meta else int(frame[key]) for key in ("w", "h")}
        mask = None
        if "mask_path" in frame:
            pil = Image.open(data_dir / PurePath(frame["mask_path"]))
            arr = np.array(pil)
            if arr.ndim != 2:
                raise ValueError("The mask image should have 1 channel")
            mask = arr.astype(bool)
        frames.append({"image": fname, "K": np.array([[intr["fl_x"], 0, intr["cx"]], [0, intr["fl_y"], intr["cy"]],
                                                      [0, 0, 1]]), **size, "mask": mask,
                       "c2w_opengl": np.array(frame["transform_matrix"], dtype=float)})
    with_mask = [f["mask"] is not None for f in frames]
    assert all(with_mask) or not any(with_mask), "mask_path must be on every frame or none"
    points = None
    if "ply_file_path" in meta:
        points = read_ply_points(data_dir / meta["ply_file_path"])
    return {"frames": frames, "points": points, "meta": meta}


def test_nerfstudio_1_1_5_parser_opens_images_masks_and_points(exported):
    parsed = nerfstudio_data_parser(exported / "exports" / "nerfstudio" / "transforms.json")
    cams = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    index = {f.image_name: f for f in FrameIndex.model_validate_json((exported / "frames.json").read_text()).frames}
    by_image = {Path(f.image_name).as_posix(): f for f in cams.registered()}
    frames_dir = (exported / "frames").resolve()
    assert len(parsed["frames"]) == len(by_image)
    assert parsed["points"] is not None and len(parsed["points"]) > 50, "splatfacto would start from random points"
    masked = 0
    for fr in parsed["frames"]:
        name = fr["image"].resolve().relative_to(frames_dir).as_posix()
        cam = by_image[name]
        np.testing.assert_allclose(fr["K"], cam.K(), rtol=1e-9)  # each frame its own intrinsics
        assert (fr["w"], fr["h"]) == (cam.width, cam.height)
        # The same sparse points land on the same pixels through the export and through cameras.json.
        c2w_ns = opengl_to_opencv_c2w(fr["c2w_opengl"])
        pts_ns = parsed["points"]
        ours = read_ply_points(exported / "sfm" / "points3d.ply")
        np.testing.assert_allclose(project(fr["K"], c2w_ns, pts_ns), project(cam.K(), cam.c2w(), ours), atol=1e-2)
        # nerfstudio's masks: False (0) = ignore = where our mask marks a person.
        assert fr["mask"] is not None and fr["mask"].shape == (cam.height, cam.width)
        rec = index[name]
        if rec.mask_name:
            person = cv2.imread(str(exported / "masks" / rec.mask_name), cv2.IMREAD_GRAYSCALE) > 127
            assert person.any()
            np.testing.assert_array_equal(fr["mask"], ~person)
            masked += 1
        else:
            assert fr["mask"].all()
    assert masked > 0
    # nerfstudio's own world for COLMAP data (ns-process-data): z up. The cameras' mean up is near +z.
    ups = np.stack([fr["c2w_opengl"][:3, 1] for fr in parsed["frames"]])
    assert ups.mean(0)[2] > 0.5


def nerfstudio_instant_ngp_parser(transforms: Path) -> dict:
    """nerfstudio 1.1.5, nerfstudio/data/dataparsers/instant_ngp_dataparser.py, InstantNGP._generate_dataparser_outputs:
    images at data / file_path; k1, k2, p1, p2, aabb_scale, cx, cy, w, h read from the top level; fl_x (or x_fov,
    camera_angle_x) and fl_y likewise (get_focal_lengths raises AttributeError without them)."""
    meta = json.loads(transforms.read_text())
    images = [transforms.parent / Path(f["file_path"]) for f in meta["frames"]]
    distortion = [float(meta[k]) for k in ("k1", "k2", "p1", "p2")]
    if "fl_x" not in meta or "fl_y" not in meta:
        raise AttributeError("Focal length cannot be calculated from transforms.json (missing fields).")
    return {"images": images, "distortion": distortion, "aabb_scale": meta["aabb_scale"], "fl_x": float(meta["fl_x"]),
            "fl_y": float(meta["fl_y"]), "cx": float(meta["cx"]), "cy": float(meta["cy"]), "w": int(meta["w"]),
            "h": int(meta["h"]), "frames": meta["frames"]}


def test_instant_ngp_parser_of_nerfstudio_1_1_5_accepts_it(exported):
    parsed = nerfstudio_instant_ngp_parser(exported / "exports" / "instant_ngp" / "transforms.json")
    cams = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    assert all(p.is_file() for p in parsed["images"]) and len(parsed["images"]) == len(cams.registered())
    focals = sorted(f.K()[0, 0] for f in cams.registered())
    assert parsed["fl_x"] == pytest.approx(focals[len(focals) // 2])
    first = cams.registered()[0]
    assert (parsed["w"], parsed["h"]) == (first.width, first.height)
    # instant-ngp itself reads per-frame intrinsics: kept on every frame.
    by_path = {fr["file_path"]: fr for fr in parsed["frames"]}
    for f in cams.registered():
        assert by_path["../../frames/" + f.image_name]["fl_x"] == pytest.approx(f.K()[0, 0])


def test_sitcoms3d_release_loaders_get_each_frames_intrinsics_gravity_up_float32(exported):
    """The sitcoms3D release (github.com/ethanweber/sitcoms3D, data_demo notebook and its utils): frames looked
    up by `image_name` inside the room's images/ folder; intrinsics compared as float32 with the COLMAP
    model's; the NeRF world gravity-aligned with +y up."""
    release = json.loads((exported / "exports" / "sitcoms3d" / "cameras.json").read_text())
    cams = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    by_release_name = {f.image_name.removeprefix("images/"): f for f in cams.registered()}
    assert len(release["frames"]) == len(by_release_name)
    pct = np.array(release["point_cloud_transform"], dtype=np.float32)
    scale = np.float32(release["scale_factor"])
    ups = []
    for fr in release["frames"]:
        assert not fr["image_name"].startswith("images/")
        cam = by_release_name[fr["image_name"]]
        K32 = np.array(fr["intrinsics"], dtype=np.float32)
        assert np.array_equal(K32, cam.K().astype(np.float32))  # the notebook's equality, in float32
        assert np.array_equal(np.array(fr["intrinsics"]), K32.astype(float))  # values are float32 values
        c2w = np.array(fr["camtoworld"], dtype=np.float32).astype(float)
        c2w[:3, 3] *= scale
        back = np.linalg.inv(pct.astype(float)) @ c2w  # the release: nerf camera = pct @ colmap camera / scale
        np.testing.assert_allclose(opengl_to_opencv_c2w(back), cam.c2w(), atol=1e-4)
        ups.append(c2w[:3, 1])  # OpenGL camera y = up
    mean_up = np.mean(ups, axis=0)
    angle = np.degrees(np.arccos(mean_up[1] / np.linalg.norm(mean_up)))
    assert angle < 0.5, f"mean camera up is {angle:.1f} degrees off +y"


def test_viewer_glb_is_y_up_in_trimesh_5_2_5_and_states_its_unit(tmp_path):
    """trimesh 5.2.5 (a glTF 2.0 consumer, like every viewer: +Y up) loads nerf/mesh.glb's writer output with
    the floor below the cameras; the scene's extras name the unit and the way back to the SfM world; the
    COLMAP-frame GLB keeps the SfM coordinates."""
    trimesh = pytest.importorskip("trimesh")
    from services.nerf.export import gltf_from_world, viewer_mesh_extras, write_mesh
    from shared.contracts.cameras import CameraFrame
    from shared.geometry.conventions import look_at

    # COLMAP-like world, tilted: gravity is not an axis. Cameras 1.5 above a floor, looking at its centre.
    tilt = np.linalg.qr(np.array([[1.0, 0.3, 0.1], [-0.2, 1.0, 0.4], [0.1, -0.3, 1.0]]))[0]
    tilt *= np.sign(np.linalg.det(tilt))
    up_world = tilt @ np.array([0.0, 0.0, 1.0])
    frames = []
    for i, az in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False)):
        eye = tilt @ np.array([3 * np.cos(az), 3 * np.sin(az), 1.5])
        frames.append(CameraFrame(image_name=f"f{i}.png", width=64, height=48, registered=True,
                                  intrinsics=[[50, 0, 32], [0, 50, 24], [0, 0, 1]],
                                  camtoworld=look_at(eye, tilt @ np.array([0.0, 0.0, 1.5]), up=up_world).tolist()))
    cams = CamerasFile(frames=frames)
    floor = (np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0.0]]) @ tilt.T).astype(np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    to_gltf = gltf_from_world(cams)
    viewer = write_mesh(tmp_path / "mesh.glb", floor, faces, world_to_file=to_gltf, extras=viewer_mesh_extras(to_gltf))
    colmap = write_mesh(tmp_path / "mesh_colmap.glb", floor, faces, extras=viewer_mesh_extras(None))

    loaded = trimesh.load(viewer, force="mesh")
    verts = np.asarray(loaded.vertices)
    assert np.ptp(verts[:, 1]) < 1e-5  # the floor is horizontal in glTF's frame
    eyes_gltf = np.stack([f.c2w()[:3, 3] for f in frames]) @ to_gltf[:3, :3].T + to_gltf[:3, 3]
    np.testing.assert_allclose(eyes_gltf[:, 1] - verts[0, 1], 1.5, atol=1e-5)  # cameras 1.5 above it, +Y up
    doc = json.loads(viewer.read_bytes()[20:20 + int.from_bytes(viewer.read_bytes()[12:16], "little")])
    extras = doc["scenes"][0]["extras"]
    assert extras["unit"] == "sfm"
    back = np.array(extras["world_from_file"])
    np.testing.assert_allclose(verts @ back[:3, :3].T + back[:3, 3], floor, atol=1e-5)
    np.testing.assert_allclose(np.asarray(trimesh.load(colmap, force="mesh").vertices), floor, atol=1e-6)


def release_colmap_intrinsics(colmap_dir: Path) -> dict[str, np.ndarray]:
    """The sitcoms3D release's load_colmap_cameras_from_sitcom_location (its utils, reading COLMAP's binary
    model with read_model.py): per image name, K from cameras_data[image id] (3 params: f, cx, cy), float32."""
    import struct

    data = (colmap_dir / "cameras.bin").read_bytes()
    cameras, pos = {}, 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        cam_id, model_id, _, _ = struct.unpack_from("<iiQQ", data, pos)
        assert model_id == 0, "the release's loader takes SIMPLE_PINHOLE (3 parameters)"
        cameras[cam_id] = struct.unpack_from("<3d", data, pos + 24)
        pos += 24 + 24
    data = (colmap_dir / "images.bin").read_bytes()
    out, pos = {}, 8
    for _ in range(struct.unpack_from("<Q", data, 0)[0]):
        image_id = struct.unpack_from("<i", data, pos)[0]
        end = data.index(b"\0", pos + 64)
        name = data[pos + 64:end].decode()
        n_points = struct.unpack_from("<Q", data, end + 1)[0]
        pos = end + 9 + 24 * n_points
        f, cx, cy = cameras[image_id]  # KeyError where no camera has the image's id
        out[name] = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=np.float32)
    return out


def test_sitcoms3d_release_colmap_model_gives_each_image_its_own_camera(exported):
    ours = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    release = json.loads((exported / "exports" / "sitcoms3d" / "cameras.json").read_text())
    loaded = release_colmap_intrinsics(exported / "exports" / "sitcoms3d" / "colmap")
    by_release_name = {f.image_name.removeprefix("images/"): f for f in ours.registered()}
    assert set(loaded) == set(by_release_name) == {fr["image_name"] for fr in release["frames"]}
    for fr in release["frames"]:
        assert np.array_equal(loaded[fr["image_name"]], by_release_name[fr["image_name"]].K().astype(np.float32))
        assert np.array_equal(loaded[fr["image_name"]], np.array(fr["intrinsics"], dtype=np.float32))


def nerfstudio_sitcoms3d_parser(data: Path, downscale_factor: int = 4, include_semantics: bool = True) -> dict:
    """nerfstudio 1.1.5, nerfstudio/data/dataparsers/sitcoms3d_dataparser.py, Sitcoms3D._generate_dataparser_outputs,
    and what its datasets then open: images at data / images_<factor> / image_name; the camera size 2 cx, 2 cy
    (Cameras._init_get_height_width, truncated) scaled by 1 / factor rounding down (rescale_output_resolution,
    "floor"), which full_images_datamanager asserts the image has; one cx and one cy for all frames (asserted);
    with include_semantics, panoptic_classes.json's "thing" and "thing_colors", mask_classes ["person"], and per
    image the path with images_<factor> -> segmentations_<factor>/thing and .jpg -> .png, read by
    get_semantics_and_mask_tensors_from_path as int64 labels, mask = not a person."""
    cameras_json = json.loads((data / "cameras.json").read_text())
    images_folder = f"images_{downscale_factor}" if downscale_factor != 1 else "images"
    segmentations_folder = f"segmentations_{downscale_factor}" if downscale_factor != 1 else "segmentations"
    frames = []
    for frame in cameras_json["frames"]:
        image_filename = data / images_folder / frame["image_name"]
        K = np.array(frame["intrinsics"], dtype=np.float32)
        frames.append({"image": image_filename, "K": K, "c2w": np.array(frame["camtoworld"], dtype=np.float32)[:3]})
    cx = np.array([f["K"][0, 2] for f in frames])
    cy = np.array([f["K"][1, 2] for f in frames])
    assert np.all(cx[0] == cx), "Not all cameras have the same cx. Our Cameras class does not support this."
    assert np.all(cy[0] == cy), "Not all cameras have the same cy. Our Cameras class does not support this."
    width, height = int(int(2 * cx[0]) * (1.0 / downscale_factor)), int(int(2 * cy[0]) * (1.0 / downscale_factor))
    classes = mask_indices = None
    if include_semantics:
        panoptic_classes = json.loads((data / "panoptic_classes.json").read_text())
        classes, colors = panoptic_classes["thing"], panoptic_classes["thing_colors"]
        assert len(colors) == len(classes) and all(len(c) == 3 for c in colors)
        mask_indices = [classes.index(mask_class) for mask_class in ["person"]]
    for f in frames:
        image = np.array(Image.open(f["image"]))  # InputDataset.get_numpy_image
        assert image.shape[:2] == (height, width), (
            f"The size of image ({image.shape[1]}, {image.shape[0]}) loaded does not match the camera parameters "
            f"({width}, {height})")
        f["rgb"] = image
        if include_semantics:
            seg = Path(str(f["image"]).replace(images_folder, str(Path(segmentations_folder) / "thing"))
                       .replace(".jpg", ".png"))
            semantics = np.array(Image.open(seg), dtype="int64")[..., None]
            assert semantics.shape == (height, width, 1)
            assert semantics.min() >= 0 and semantics.max() < len(classes)
            f["mask"] = np.sum(semantics == np.array(mask_indices).reshape(1, 1, -1), axis=-1, keepdims=True) == 0
    return {"frames": frames, "classes": classes, "size": (width, height)}


@pytest.mark.parametrize("include_semantics", [True, False])
def test_nerfstudio_1_1_5_sitcoms3d_parser_opens_images_4_and_the_person_segmentation(exported, include_semantics):
    release_dir = exported / "exports" / "sitcoms3d"
    parsed = nerfstudio_sitcoms3d_parser(release_dir, include_semantics=include_semantics)
    cams = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    index = {f.image_name: f for f in FrameIndex.model_validate_json((exported / "frames.json").read_text()).frames}
    by_release_name = {f.image_name.removeprefix("images/"): f for f in cams.registered()}
    assert len(parsed["frames"]) == len(by_release_name)
    w, h = parsed["size"]
    masked = 0
    for fr in parsed["frames"]:
        name = fr["image"].relative_to(release_dir / "images_4").as_posix()
        cam = by_release_name[name]
        assert (w, h) == (cam.width // 4, cam.height // 4)
        full = cv2.cvtColor(cv2.imread(str(exported / "frames" / cam.image_name)), cv2.COLOR_BGR2RGB)
        small = cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)
        assert np.abs(fr["rgb"].astype(int) - small.astype(int)).mean() < 3  # the frame itself, downscaled
        if not include_semantics:
            continue
        assert parsed["classes"][1] == "person"  # the release's own loader: segmentation value 1 is a person
        rec = index[cam.image_name]
        if rec.mask_name:
            person = cv2.imread(str(exported / "masks" / rec.mask_name), cv2.IMREAD_GRAYSCALE) > 127
            person = blocks(person, 4, np.max) > 0  # a 4 x 4 block with any person pixel is ignored
            assert person.any()
            np.testing.assert_array_equal(fr["mask"][..., 0], ~person)  # nerfstudio ignores the people
            masked += 1
        else:
            assert fr["mask"].all()
    assert masked > 0 or not include_semantics


def sitcoms3d_release_dataset(data: Path, intrinsics: dict[str, np.ndarray]) -> dict[str, dict]:
    """The sitcoms3D release's training loader (github.com/ethanweber/sitcoms3D @895d75c,
    sitcoms3D/nerf/datasets/sitcom3D.py, Sitcom3DDataset with img_downscale 1): image_filenames = os.listdir(images);
    get_image_paths asserts each is an image of the COLMAP model (`intrinsics` here: K per image name, as read from
    colmap/ by release_colmap_intrinsics) and exists under images/; get_img opens images/<name> with PIL, RGB;
    get_mask opens segmentations/thing/<name[:-4]>.png, person = value 1, resized (nearest) to width_height_from_intr
    = int(2 cx), int(2 cy); the pixels of image and mask are then paired one for one (read_meta's valid_rays)."""
    listed = sorted(p.name for p in (data / "images").iterdir())
    assert set(listed) <= set(intrinsics), f"not images of the COLMAP model: {sorted(set(listed) - set(intrinsics))[:3]}"
    out = {}
    for name in listed:
        K = intrinsics[name]
        img = np.array(Image.open(data / "images" / name).convert("RGB"))
        panoptic = np.array(Image.open(data / "segmentations" / "thing" / ("%s.png" % name[:-4])))
        mask = (panoptic == 1).astype(np.uint8)
        w, h = int(2 * K[0, 2]), int(2 * K[1, 2])
        mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
        assert img.shape[:2] == mask.shape, f"{name}: image {img.shape[1]}x{img.shape[0]}, rays {w}x{h}"
        out[name] = {"rgb": img, "person": mask == 1}
    return out


def test_sitcoms3d_release_loader_and_nerfstudio_open_the_full_resolution_folders(exported):
    release_dir = exported / "exports" / "sitcoms3d"
    cams = CamerasFile.model_validate_json((exported / "cameras.json").read_text())
    index = {f.image_name: f for f in FrameIndex.model_validate_json((exported / "frames.json").read_text()).frames}
    by_release_name = {f.image_name.removeprefix("images/"): f for f in cams.registered()}
    loaded = sitcoms3d_release_dataset(release_dir, release_colmap_intrinsics(release_dir / "colmap"))
    assert set(loaded) == set(by_release_name)
    masked = 0
    for name, fr in loaded.items():
        cam = by_release_name[name]
        full = cv2.cvtColor(cv2.imread(str(exported / "frames" / cam.image_name)), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(fr["rgb"], full)  # the frame itself (cx, cy at its centre here)
        rec = index[cam.image_name]
        person = (cv2.imread(str(exported / "masks" / rec.mask_name), cv2.IMREAD_GRAYSCALE) > 127
                  if rec.mask_name else np.zeros(full.shape[:2], bool))
        np.testing.assert_array_equal(fr["person"], person)
        masked += int(person.any())
    assert masked > 0
    parsed = nerfstudio_sitcoms3d_parser(release_dir, downscale_factor=1)
    assert len(parsed["frames"]) == len(loaded)
    for fr in parsed["frames"]:
        name = fr["image"].relative_to(release_dir / "images").as_posix()
        np.testing.assert_array_equal(fr["rgb"], loaded[name]["rgb"])
        np.testing.assert_array_equal(fr["mask"][..., 0], ~loaded[name]["person"])


def write_release(tmp_path: Path, names: list[str], size: tuple[int, int], K: list[list[float]],
                  masked: set[str]) -> tuple[Path, CamerasFile, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A release folder from supplied cameras: PNG frames (lossless, to compare pixels) of `size`, a person mask
    for the frames in `masked`."""
    from services.sfm.export import sitcoms3d_release, write_release_images
    from shared.contracts.cameras import CameraFrame

    frames_dir, masks_dir, out = tmp_path / "frames", tmp_path / "masks", tmp_path / "release"
    masks_dir.mkdir(parents=True)
    rng = np.random.default_rng(0)
    width, height = size
    frames, mask_names, pixels, persons = [], {}, {}, {}
    for i, name in enumerate(names):
        (frames_dir / name).parent.mkdir(parents=True, exist_ok=True)
        noise = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
        smooth = cv2.normalize(cv2.GaussianBlur(noise, (0, 0), 2.0), None, 0, 255, cv2.NORM_MINMAX)
        cv2.imwrite(str(frames_dir / name), smooth)  # smooth, so that a .jpg stays close to it
        pixels[name] = cv2.imread(str(frames_dir / name))  # as stored
        frames.append(CameraFrame(image_name=name, width=width, height=height, registered=True, intrinsics=K,
                                  camtoworld=[[1, 0, 0, i * 0.1], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        persons[name] = np.zeros((height, width), bool)
        if name in masked:
            persons[name][10:40, 20 + 10 * i:40 + 10 * i] = True
            cv2.imwrite(str(masks_dir / f"m{i}.png"), persons[name].astype(np.uint8) * 255)
            mask_names[name] = f"m{i}.png"
    cams = CamerasFile(frames=frames)
    out.mkdir()
    (out / "cameras.json").write_text(json.dumps(sitcoms3d_release(cams, np.zeros((0, 3)))))
    write_release_images(cams, mask_names, frames_dir, masks_dir, out)
    return out, cams, pixels, persons


def blocks(a: np.ndarray, factor: int, reduce) -> np.ndarray:
    h, w = a.shape[0] // factor, a.shape[1] // factor
    return reduce(a[:h * factor, :w * factor].reshape(h, factor, w, factor, *a.shape[2:]).astype(float), axis=(1, 3))


def test_release_frames_in_subfolders_are_flat_and_follow_both_consumers(tmp_path):
    """Video frames are `<video>/sNNN_NNNNNN.jpg`: the release's loader lists one flat images/ folder, so they are
    joined into one name; the parser's .jpg -> .png rename finds their segmentation; a frame without a person mask
    is all "thing" (0); sizes that do not divide by 4 round down as nerfstudio does, each pixel of images_4 the
    mean of a 4 x 4 block of the frame (the intrinsics scale by exactly 1/4)."""
    from services.sfm.export import release_image_name

    names = [f"clip/s000_{i:06d}.png" for i in range(3)]
    out, cams, pixels, persons = write_release(tmp_path, names, (66, 50), [[60, 0, 33], [0, 60, 25], [0, 0, 1]],
                                               masked=set(names[:2]))
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"clip__s000_{i:06d}.png" for i in range(3)]
    loaded = sitcoms3d_release_dataset(out, {release_image_name(f.image_name): f.K() for f in cams.frames})
    parsed = nerfstudio_sitcoms3d_parser(out)
    assert parsed["size"] == (16, 12) and len(parsed["frames"]) == 3
    for f, fr in zip(cams.frames, parsed["frames"]):
        name = release_image_name(f.image_name)
        assert fr["image"] == out / "images_4" / name
        rgb = cv2.cvtColor(pixels[f.image_name], cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(loaded[name]["rgb"], rgb)
        np.testing.assert_array_equal(loaded[name]["person"], persons[f.image_name])
        assert np.abs(fr["rgb"].astype(float) - blocks(rgb, 4, np.mean)).max() <= 1.0
        np.testing.assert_array_equal(fr["mask"][..., 0], blocks(persons[f.image_name], 4, np.max) == 0)
    assert parsed["frames"][2]["mask"].all() and not parsed["frames"][0]["mask"].all()


@pytest.mark.parametrize("cx,cy", [(40.0, 20.0), (26.5, 31.0)])
def test_supplied_cameras_off_centre_get_images_of_2cx_by_2cy_with_their_pixels_in_place(tmp_path, cx, cy):
    """Supplied cameras whose principal point is off the centre of a 66 x 50 frame: both consumers take the image
    to be int(2 cx) x int(2 cy) (nerfstudio's Cameras, the release's width_height_from_intr), so the frame is cut or
    padded at the right and bottom to that size with its pixels where they were (the intrinsics still hold), padding
    labelled a person so that both ignore it, and images_4 is that canvas in 4 x 4 blocks."""
    from services.sfm.export import release_image_name

    names = ["a.png", "b.jpg"]
    K = [[60.0, 0, cx], [0, 60.0, cy], [0, 0, 1]]
    out, cams, pixels, persons = write_release(tmp_path, names, (66, 50), K, masked={"a.png"})
    width, height = int(2 * cx), int(2 * cy)
    loaded = sitcoms3d_release_dataset(out, {release_image_name(f.image_name): f.K() for f in cams.frames})
    parsed = nerfstudio_sitcoms3d_parser(out)
    full = nerfstudio_sitcoms3d_parser(out, downscale_factor=1)
    assert parsed["size"] == (width // 4, height // 4) and full["size"] == (width, height)
    for f, fr, fr1 in zip(cams.frames, parsed["frames"], full["frames"]):
        name = release_image_name(f.image_name)
        rgb = cv2.cvtColor(pixels[f.image_name], cv2.COLOR_BGR2RGB)
        canvas = np.zeros((height, width, 3), np.uint8)
        ignored = np.ones((height, width), bool)
        h, w = min(height, 50), min(width, 66)
        canvas[:h, :w], ignored[:h, :w] = rgb[:h, :w], persons[f.image_name][:h, :w]
        tol = 0 if name.endswith(".png") else 3  # a .jpg canvas that differs from the frame is encoded again
        for got in (loaded[name]["rgb"], fr1["rgb"]):
            assert got.shape == canvas.shape and np.abs(got.astype(int) - canvas.astype(int)).mean() <= tol
        np.testing.assert_array_equal(loaded[name]["person"], ignored)
        np.testing.assert_array_equal(fr1["mask"][..., 0], ~ignored)
        assert np.abs(fr["rgb"].astype(float) - blocks(canvas, 4, np.mean)).mean() <= 1.0 + tol
        np.testing.assert_array_equal(fr["mask"][..., 0], blocks(ignored, 4, np.max) == 0)
