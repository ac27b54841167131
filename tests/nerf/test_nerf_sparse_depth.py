"""Sparse depth supervision: the SfM tracks reader, the depth rays, the band loss and its configuration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from tests.nerf.nerf_testkit import dataset_of, small_trainer_config

from services.nerf.config import BaselineModelConfig, LossConfig, SparseDepthConfig, TrainerConfig
from services.nerf.data import DepthRays, sparse_depth_rays
from services.nerf.losses import sparse_depth_loss
from services.nerf.models import NerfWHashModel
from services.nerf.stage import SPEC
from services.nerf.occupancy import OccupancyConfig, OccupancyGrid, march_rays
from services.sfm.colmap_text import SparseTracks, read_sparse_tracks
from shared.errors import InputError
from shared.contracts.scene import SceneBox


def test_read_sparse_tracks_maps_tracks_to_image_names(tmp_path: Path) -> None:
    (tmp_path / "images.txt").write_text(
        "# Image list\n"
        "3 1 0 0 0 0 0 0 1 images/b.png\n"
        "1.0 2.0 7 3.0 4.0 -1\n"
        "1 1 0 0 0 0 0 0 1 images/a.png\n"
        "\n")
    (tmp_path / "points3D.txt").write_text(
        "# 3D point list\n"
        "7 1.5 -2 3 10 20 30 0.25 3 0 1 4 3 1\n"  # image 3 twice (two keypoints), image 1 once
        "9 0 0 1 0 0 0 1.5 1 0\n")
    t = read_sparse_tracks(tmp_path)
    assert t.image_names == ["images/a.png", "images/b.png"]
    np.testing.assert_allclose(t.points, [[1.5, -2, 3], [0, 0, 1]])
    np.testing.assert_allclose(t.errors, [0.25, 1.5])
    pairs = sorted(zip(t.obs_point.tolist(), t.obs_image.tolist()))
    assert pairs == [(0, 0), (0, 1), (1, 0)]
    assert t.track_lengths().tolist() == [2, 1]


def test_read_sparse_tracks_pairs_an_images_empty_points_line_and_names_a_malformed_line(tmp_path: Path) -> None:
    """COLMAP writes an empty POINTS2D line for an image without 2D points: it is the image's second line."""
    (tmp_path / "images.txt").write_text(
        "# Image list\n"
        "1 1 0 0 0 0 0 0 1 images/a.png\n"
        "\n"
        "2 1 0 0 0 0 0 0 1 images/b  c.png\n"
        "1.0 2.0 7\n"
        "3 1 0 0 0 0 0 0 1 images/d.png\n"
        "\n")
    (tmp_path / "points3D.txt").write_text("7 1.5 -2 3 10 20 30 0.25 2 0 3 0\n")
    t = read_sparse_tracks(tmp_path)
    assert t.image_names == ["images/a.png", "images/b  c.png", "images/d.png"]
    assert sorted(t.obs_image.tolist()) == [1, 2]
    good_images = (tmp_path / "images.txt").read_text()
    (tmp_path / "images.txt").write_text("# Image list\n1.5 2.0 7 3.0 4.0 -1 1 1 1 1 1\n\n")  # a points line as a pose
    with pytest.raises(InputError, match="images.txt line 2"):
        read_sparse_tracks(tmp_path)
    (tmp_path / "images.txt").write_text(good_images)
    for bad in ("7 1.5 -2 3 10 20 30 0.25 2\n", "7 1.5 -2\n", "7 x -2 3 10 20 30 0.25 2 0\n"):
        (tmp_path / "points3D.txt").write_text("# points\n" + bad)
        with pytest.raises(InputError, match="points3D.txt line 2"):
            read_sparse_tracks(tmp_path)


def _tracks_seen_by_all(points: np.ndarray, names: list[str], errors: np.ndarray | None = None) -> SparseTracks:
    n = len(points)
    return SparseTracks(points=points, errors=np.zeros(n) if errors is None else errors, image_names=list(names),
                        obs_point=np.repeat(np.arange(n), len(names)), obs_image=np.tile(np.arange(len(names)), n))


def test_depth_rays_go_through_their_points_and_skip_masks_short_tracks_and_far_points(scene, scene_box) -> None:
    names = scene.train_names[:3]
    size = scene.images[names[0]].shape[0]
    masks = [np.zeros((size, size), bool) for _ in names]
    masks[0][:, : size // 2] = True  # a person over the left half of the first image
    data = dataset_of(scene, names, scene_box, masks)
    pts = scene.points[:-4]  # the surface points (the last four are outliers far outside the box)
    tracks = _tracks_seen_by_all(scene.points, names)
    rays = sparse_depth_rays(data, tracks, SparseDepthConfig(min_track_length=2))
    assert len(rays) > 0
    hit = scene_box.model_to_world((rays.origins + rays.dirs * rays.depth[:, None]).double().numpy())
    dist = np.linalg.norm(hit[:, None] - pts[None], axis=-1).min(axis=1)
    assert dist.max() < 1e-4 * scene_box.scale  # each ray ends on a sparse point
    np.testing.assert_allclose(rays.dirs.norm(dim=1).numpy(), 1.0, atol=1e-5)
    in_box = np.all(np.abs(scene_box.world_to_model(pts)) < 1.0, axis=1)
    per_image = [len(sparse_depth_rays(dataset_of(scene, [n], scene_box, [m]), tracks,
                                       SparseDepthConfig(min_track_length=2))) for n, m in zip(names, masks)]
    assert sum(per_image) == len(rays)
    assert per_image[0] < per_image[1]  # the masked half gives no rays
    assert max(per_image) <= in_box.sum()  # the outliers outside the box give none
    # Tracks shorter than the minimum (here every point is seen 3 times) and large errors give none.
    assert len(sparse_depth_rays(data, tracks, SparseDepthConfig(min_track_length=4))) == 0
    noisy = _tracks_seen_by_all(scene.points, names, errors=np.full(len(scene.points), 5.0))
    assert len(sparse_depth_rays(data, noisy, SparseDepthConfig(min_track_length=2, max_error_px=2.0))) == 0


def test_march_keeps_every_sample_past_keep_from_in_empty_cells() -> None:
    grid = OccupancyGrid(OccupancyConfig(resolution=8), -torch.ones(3), torch.ones(3), 0.05)
    grid.occupied.zero_()  # all empty
    o = torch.tensor([[0.0, 0.0, -0.9]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    near, far = torch.zeros(1), torch.full((1,), 1.5)
    assert march_rays(o, d, near, far, 0.05, grid).num_samples == 0
    s = march_rays(o, d, near, far, 0.05, grid, keep_from=torch.tensor([1.0]))
    assert s.num_samples == 10 and bool((s.t_mid >= 1.0).all())


def _band_shares(model: NerfWHashModel, rays: DepthRays, band: torch.Tensor) -> tuple[float, float, float]:
    with torch.no_grad():
        s = model.depth_weights(rays, band)
        r = s.ray_indices
        t_r = rays.depth[r]
        front = torch.zeros(len(rays)).index_add(0, r, s.weights * (s.t_mid < t_r - band[r]))
        inside = torch.zeros(len(rays)).index_add(0, r, s.weights * ((s.t_mid - t_r).abs() <= band[r]))
        depth = torch.zeros(len(rays)).index_add(0, r, s.weights * s.t_mid) / inside.add(front).clamp_min(1e-6)
    return float(front.mean()), float(inside.mean()), float((depth - rays.depth).abs().max())


def test_depth_loss_pulls_the_ray_termination_to_the_points_depth() -> None:
    """A foggy untrained field; depth rays from one camera through points 1.2 model units away: the depth loss
    alone clears the way and ends the rays in the band."""
    torch.manual_seed(0)
    cfg = small_trainer_config().model
    cfg = cfg.model_copy(update={"field": cfg.field.model_copy(update={"density_bias": 1.0})})  # fog: σ ~ e
    box = SceneBox(aabb_min=[-1.0, -1.0, -1.0], aabb_max=[1.0, 1.0, 1.0])
    model = NerfWHashModel(cfg, num_images=1, scene_box=box)
    gen = torch.Generator().manual_seed(0)
    dirs = torch.nn.functional.normalize(torch.randn(64, 3) * 0.15 + torch.tensor([0.0, 0.0, 1.0]), dim=1)
    rays = DepthRays(origins=torch.tensor([[0.0, 0.0, -0.8]]).expand(64, 3).contiguous(), dirs=dirs,
                     depth=torch.full((64,), 1.2))
    band = torch.full((64,), 0.06)
    loss_cfg = LossConfig(depth_free_space_weight=1.0, depth_surface_weight=1.0)
    front0, inside0, _ = _band_shares(model, rays, band)
    assert front0 > 0.5  # the fog stops the rays early
    opt = torch.optim.Adam(model.field.static.parameters(), lr=2e-2)
    for step in range(200):
        model.on_train_step(step, gen)
        loss = sparse_depth_loss(model.depth_weights(rays, band, gen), rays.depth, band, loss_cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    front, inside, depth_err = _band_shares(model, rays, band)
    assert front < 0.05 and inside > 0.9, (front0, inside0, front, inside)
    assert depth_err < 0.06


def test_sparse_depth_config_is_checked() -> None:
    with pytest.raises(ValidationError, match="nerfw-hash"):
        TrainerConfig(model=BaselineModelConfig(), loss=LossConfig(depth_free_space_weight=0.1))
    TrainerConfig(model=BaselineModelConfig())  # no depth loss: fine
    assert not SPEC.make_config({}, "quick").trainer.loss.uses_sparse_depth  # opt-in
    on = {"trainer": {"loss": {"depth_free_space_weight": 0.02, "depth_surface_weight": 0.02}}}
    assert SPEC.make_config(on, "quick").trainer.loss.uses_sparse_depth
    with pytest.raises(ValidationError, match="nerfw-hash"):
        SPEC.make_config({"trainer": {**on["trainer"], "model": {"kind": "nerfw-baseline"}}}, "quick")
    with pytest.raises(ValidationError):
        LossConfig(depth_surface_weight=-1.0)
    with pytest.raises(ValidationError):
        SparseDepthConfig(band=0.0)
    with pytest.raises(ValidationError):
        SparseDepthConfig(rays_per_step=0)
    with pytest.raises(ValidationError):
        TrainerConfig.model_validate({"sparse_depth": {"rays": 3}})  # unknown keys are refused
    assert not LossConfig().uses_sparse_depth and LossConfig(depth_surface_weight=0.5).uses_sparse_depth


def _write_text_model(root: Path, names: list[str], points: np.ndarray) -> None:
    """A COLMAP text model whose every point is seen by every image (pose lines only: the reader needs no more)."""
    root.mkdir(parents=True, exist_ok=True)
    images = "".join(f"{i + 1} 1 0 0 0 0 0 0 1 {n}\n\n" for i, n in enumerate(names))
    track = " ".join(f"{i + 1} 0" for i in range(len(names)))
    pts = "".join(f"{k + 1} {p[0]} {p[1]} {p[2]} 0 0 0 0.1 {track}\n" for k, p in enumerate(points))
    (root / "images.txt").write_text(images)
    (root / "points3D.txt").write_text(pts)


def test_stage_reads_the_sfm_text_model_for_depth_rays_and_warns_without_it(tmp_path: Path, scene, scene_box) -> None:
    from services.nerf.config import NerfStageConfig
    from services.nerf.stage import _depth_rays
    from shared.contracts import artifacts as keys
    from shared.stage_context import SilentContext
    from shared.store.local import LocalStore

    data = dataset_of(scene, scene.train_names, scene_box)
    store = LocalStore(tmp_path / "store")
    on = NerfStageConfig.model_validate({"trainer": {"loss": {"depth_free_space_weight": 0.02,
                                                              "depth_surface_weight": 0.02}}})
    ctx = SilentContext()
    assert _depth_rays(store, tmp_path / "w0", data, on, ctx) is None and not ctx.warnings  # known cameras: no points
    store.put_bytes(keys.SPARSE_POINTS, b"ply")  # points without their tracks: said
    assert _depth_rays(store, tmp_path / "w0", data, on, ctx) is None and "no SfM text model" in ctx.warnings[0]
    _write_text_model(store.root / keys.SFM_MODEL_TEXT, scene.train_names, scene.points)
    rays = _depth_rays(store, tmp_path / "w1", data, on, ctx)
    expected = sparse_depth_rays(data, _tracks_seen_by_all(scene.points, scene.train_names), on.trainer.sparse_depth)
    assert rays is not None and len(rays) == len(expected) > 100 and len(ctx.warnings) == 1  # every image read
    assert _depth_rays(store, tmp_path / "w2", data, NerfStageConfig(), ctx) is None  # the loss is off: no rays
    store.put_bytes(keys.SFM_MODEL_TEXT + "points3D.txt", b"7 1.5 -2\n")  # a malformed model: said, trained without
    assert _depth_rays(store, tmp_path / "w3", data, on, ctx) is None and "does not read" in ctx.warnings[-1]


def test_training_with_depth_rays_ends_them_nearer_their_points_and_reports_the_term(tmp_path: Path, scene,
                                                                                      scene_box) -> None:
    """The trainer's depth term end to end: after the same steps, less of the depth rays' light stops in front of
    their points with the loss than without, and the progress log carries the term only with it."""
    from services.nerf.trainer import load_model, train
    from shared.stage_context import SilentContext

    data = dataset_of(scene, scene.train_names, scene_box)
    rays = sparse_depth_rays(data, _tracks_seen_by_all(scene.points, scene.train_names), SparseDepthConfig())
    assert len(rays) > 100
    band = (rays.depth * 0.05).clamp_min(0.02)
    front = {}
    for name, loss in (("off", LossConfig()), ("on", LossConfig(depth_free_space_weight=0.05,
                                                                 depth_surface_weight=0.05))):
        ctx = SilentContext()
        config = small_trainer_config(max_steps=120, loss=loss, log_interval=20)
        assert train(config, data, ctx, tmp_path / f"{name}.pt", depth_rays=rays).steps == 120
        assert any(" depth " in m for _, m in ctx.events) == (name == "on")
        front[name] = _band_shares(load_model(tmp_path / f"{name}.pt", "cpu")[0], rays, band)[0]
    assert front["on"] < 0.6 * front["off"], front  # measured: 0.22 against 0.59 (0.59 with the term's gradient cut)
