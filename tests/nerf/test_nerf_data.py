from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from tests.nerf.nerf_testkit import dataset_of

from services.nerf.data import DataConfig, downscale_intrinsics, load_dataset
from shared.errors import InputError


def test_rays_follow_the_colmap_pixel_convention(scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names[:2], scene_box)
    frame = scene.cameras.by_name()[scene.train_names[0]]
    K, c2w = frame.K(), frame.c2w()
    rays = data.image_rays(0)
    h, w = data.sizes[0]
    # OpenCV axes, pixel centres at +0.5: check a pixel's ray against K^-1 by hand
    v, u = 5, 30
    d_cam = np.linalg.inv(K) @ np.array([u + 0.5, v + 0.5, 1.0])
    d_world = c2w[:3, :3] @ d_cam
    d_world /= np.linalg.norm(d_world)
    assert np.allclose(rays.dirs[v * w + u].numpy(), d_world, atol=1e-5)
    assert np.allclose(scene_box.model_to_world(rays.origins[0].numpy()), c2w[:3, 3], atol=1e-4)
    # rays hit the scene where the analytic depth says: the colour there matches
    assert rays.rgb is not None and torch.allclose(rays.rgb.view(h, w, 3), data.image(0))
    assert rays.image_idx.unique().tolist() == [0]


def test_masked_pixels_are_not_training_rays(scene, scene_box) -> None:
    names = scene.train_names[:2]
    mask = np.zeros((40, 40), bool)
    mask[10:20, 5:15] = True
    data = dataset_of(scene, names, scene_box, masks=[mask, None])
    assert data.num_rays == 2 * 1600 - 100
    assert torch.equal(data.valid_mask(0), torch.as_tensor(~mask))
    batch = data.sample(5000, torch.Generator().manual_seed(0))
    w = data.sizes[0][1]
    # reconstruct the pixel of each sampled ray of image 0 from its direction: none is in the mask
    frame = scene.cameras.by_name()[names[0]]
    K, R = frame.K(), frame.c2w()[:3, :3]
    sel = batch.image_idx == 0
    d_cam = batch.dirs[sel].double().numpy() @ R
    pix = d_cam @ K.T
    u, v = np.floor(pix[:, 0] / pix[:, 2]).astype(int), np.floor(pix[:, 1] / pix[:, 2]).astype(int)
    assert sel.sum() > 1000 and not mask[v, u].any()
    with pytest.raises(InputError):
        dataset_of(scene, names[:1], scene_box, masks=[np.ones((40, 40), bool)])
    assert w == 40


def test_downscale_intrinsics_keeps_the_image_centre() -> None:
    K = np.array([[100.0, 0, 50.0], [0, 100.0, 30.0], [0, 0, 1]])  # COLMAP: the centre of a 100x60 image
    K2 = downscale_intrinsics(K, (100, 60), (50, 30))
    assert np.allclose(K2, [[50, 0, 25], [0, 50, 15], [0, 0, 1]])


def test_rays_pass_through_pixel_centres(scene, scene_box) -> None:
    """The principal-point pixel's ray is the optical axis only with centres at +0.5 (COLMAP, the synthetic renderer)."""
    from services.nerf.data import camera_rays

    K = np.array([[40.0, 0, 10.0], [0, 40.0, 8.0], [0, 0, 1]])  # 20x16 image: centre between pixels 9 and 10
    rays = camera_rays(K, np.eye(4), 20, 16, scene_box)
    d = rays.dirs.reshape(16, 20, 3).numpy()
    mid = (d[7, 9] + d[8, 10] + d[7, 10] + d[8, 9]) / 4
    assert np.allclose(mid / np.linalg.norm(mid), [0, 0, 1], atol=1e-6)
    assert np.allclose(d[7, 9], -d[8, 10] * [1, 1, -1], atol=1e-6)  # symmetric about the axis


def test_load_dataset_from_disk_with_masks(tmp_path, scene, scene_box) -> None:
    img_dir, mask_dir = tmp_path / "frames", tmp_path / "masks"
    img_dir.mkdir()
    mask_dir.mkdir()
    names = scene.train_names[:2]
    for n in names:
        cv2.imwrite(str(img_dir / n), cv2.cvtColor(scene.images[n], cv2.COLOR_RGB2BGR))
    m = np.zeros((40, 40), np.uint8)
    m[:, :20] = 255
    cv2.imwrite(str(mask_dir / "person0.png"), m)
    data = load_dataset(
        scene.cameras, img_dir, scene_box, names, mask_dir=mask_dir, mask_names={names[0]: "person0.png"},
        config=DataConfig(downscale=2.0),
    )
    assert data.sizes == [(20, 20), (20, 20)]
    assert data.num_rays == 20 * 20 + 20 * 10
    assert np.allclose(data.K[0].numpy(), downscale_intrinsics(scene.cameras.by_name()[names[0]].K(), (40, 40), (20, 20)))
