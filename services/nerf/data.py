"""Ray dataset: images (optionally downscaled), per-pixel rays in the OpenCV convention, person masks dropped."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from services.nerf.config import DataConfig, SparseDepthConfig
from services.sfm.colmap_text import SparseTracks
from shared.contracts.cameras import CamerasFile
from shared.contracts.scene import SceneBox
from shared.errors import InputError, MissingArtifact
from shared.geometry.conventions import project
from shared.geometry.distortion import undistort_view

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp")


@dataclass
class RayBundle:
    """Rays in model space (unit directions), the image each comes from, and its colour when known."""

    origins: torch.Tensor  # [R, 3]
    dirs: torch.Tensor  # [R, 3]
    image_idx: torch.Tensor  # [R] int64
    rgb: torch.Tensor | None = None  # [R, 3] in [0, 1]

    def __len__(self) -> int:
        return int(self.origins.shape[0])

    def slice(self, sl: slice) -> "RayBundle":
        return RayBundle(
            self.origins[sl], self.dirs[sl], self.image_idx[sl], None if self.rgb is None else self.rgb[sl]
        )

    def select(self, idx: torch.Tensor) -> "RayBundle":
        return RayBundle(
            self.origins[idx], self.dirs[idx], self.image_idx[idx], None if self.rgb is None else self.rgb[idx]
        )

    def to(self, device: torch.device | str) -> "RayBundle":
        return RayBundle(
            self.origins.to(device), self.dirs.to(device), self.image_idx.to(device),
            None if self.rgb is None else self.rgb.to(device),
        )


@dataclass
class DepthRays:
    """Rays from a training camera's centre straight through an SfM point it saw (model space, unit directions),
    and the point's distance along the ray (model units)."""

    origins: torch.Tensor  # [D, 3]
    dirs: torch.Tensor  # [D, 3]
    depth: torch.Tensor  # [D]

    def __len__(self) -> int:
        return int(self.depth.shape[0])

    def select(self, idx: torch.Tensor) -> "DepthRays":
        return DepthRays(self.origins[idx], self.dirs[idx], self.depth[idx])

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> "DepthRays":
        pick = torch.randint(len(self), (batch_size,), generator=generator).to(self.depth.device)
        return self.select(pick)

    def to(self, device: torch.device | str) -> "DepthRays":
        return DepthRays(self.origins.to(device), self.dirs.to(device), self.depth.to(device))


def downscale_intrinsics(K: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """K for a resized image. cameras.json follows COLMAP: pixel (u, v) spans [u, u+1) x [v, v+1), its centre
    at (u + 0.5, v + 0.5), so resizing scales the whole first two rows."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    out = np.asarray(K, dtype=float).copy()
    out[0] *= sx
    out[1] *= sy
    return out


def pixel_ray_dirs(K_inv: torch.Tensor, rotation: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unit world directions through the centres of pixels (u, v) (integer indices; centres at +0.5 as in COLMAP);
    K_inv and the camera-to-world rotation broadcast ([..., 3, 3])."""
    pix = torch.stack([u + 0.5, v + 0.5, torch.ones_like(u)], dim=-1)
    d_cam = torch.einsum("...ij,...j->...i", K_inv, pix)
    d_world = torch.einsum("...ij,...j->...i", rotation, d_cam)
    return d_world / d_world.norm(dim=-1, keepdim=True)


def camera_rays(K: np.ndarray | torch.Tensor, c2w: np.ndarray | torch.Tensor, width: int, height: int,
                scene_box: SceneBox, device: torch.device | str = "cpu") -> RayBundle:
    """Every pixel's ray (row-major, model space) of one pinhole camera with OpenCV axes; image_idx is 0."""
    K_t = torch.as_tensor(np.asarray(K, dtype=np.float32) if isinstance(K, np.ndarray) else K,
                          dtype=torch.float32, device=device)
    c2w_t = torch.as_tensor(np.asarray(c2w, dtype=np.float32) if isinstance(c2w, np.ndarray) else c2w,
                            dtype=torch.float32, device=device)
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=torch.float32),
                          torch.arange(width, device=device, dtype=torch.float32), indexing="ij")
    dirs = pixel_ray_dirs(torch.linalg.inv(K_t), c2w_t[:3, :3], u.reshape(-1), v.reshape(-1))
    origins = scene_box.world_to_model(c2w_t[:3, 3]).expand_as(dirs).contiguous()
    return RayBundle(origins=origins, dirs=dirs, image_idx=torch.zeros(len(dirs), dtype=torch.int64, device=device))


class RayDataset:
    """All pixels of a set of calibrated images; the not-masked ones are the training rays."""

    def __init__(
        self,
        images: Sequence[np.ndarray],
        intrinsics: np.ndarray,
        camtoworld: np.ndarray,
        names: Sequence[str],
        scene_box: SceneBox,
        masks: Sequence[np.ndarray | None] | None = None,
    ) -> None:
        if not (len(images) == len(intrinsics) == len(camtoworld) == len(names)) or len(images) == 0:
            raise InputError("ray dataset needs one K, one camtoworld and one name per image, and at least one image")
        self.names = list(names)
        self.scene_box = scene_box
        self.sizes = [(int(im.shape[0]), int(im.shape[1])) for im in images]  # (H, W)
        self.device = torch.device("cpu")
        self.K = torch.as_tensor(np.asarray(intrinsics), dtype=torch.float32)
        self.K_inv = torch.linalg.inv(self.K)
        self.c2w = torch.as_tensor(np.asarray(camtoworld), dtype=torch.float32)
        counts = [h * w for h, w in self.sizes]
        self.image_start = torch.as_tensor(np.concatenate([[0], np.cumsum(counts)[:-1]]), dtype=torch.int64)
        self.widths = torch.as_tensor([w for _, w in self.sizes], dtype=torch.int64)
        self.pixels = torch.as_tensor(np.concatenate([_as_rgb8(im).reshape(-1, 3) for im in images]))
        keep = []
        for i, (h, w) in enumerate(self.sizes):
            m = None if masks is None else masks[i]
            if m is not None and m.shape[:2] != (h, w):
                raise InputError(f"mask of {self.names[i]} is {m.shape[:2]}, image is {(h, w)}")
            k = np.ones(h * w, dtype=bool) if m is None else ~np.asarray(m, dtype=bool).reshape(-1)
            keep.append(np.nonzero(k)[0] + int(self.image_start[i]))
        self.valid = torch.as_tensor(np.concatenate(keep), dtype=torch.int64)
        if len(self.valid) == 0:
            raise InputError("every pixel of every image is masked: no rays to train on")

    @property
    def num_images(self) -> int:
        return len(self.names)

    @property
    def num_rays(self) -> int:
        return int(self.valid.shape[0])

    def to(self, device: torch.device | str) -> "RayDataset":
        device = torch.device(device)
        for attr in ("K", "K_inv", "c2w", "image_start", "widths", "pixels", "valid"):
            setattr(self, attr, getattr(self, attr).to(device))
        self.device = device
        return self

    def rays_at(self, flat: torch.Tensor) -> RayBundle:
        """Rays of flat pixel indices into the concatenated images."""
        img = torch.searchsorted(self.image_start, flat, right=True) - 1
        local = flat - self.image_start[img]
        w = self.widths[img]
        u, v = (local % w).float(), (local // w).float()
        c2w = self.c2w[img]
        dirs = pixel_ray_dirs(self.K_inv[img], c2w[:, :3, :3], u, v)
        origins = self.scene_box.world_to_model(c2w[:, :3, 3])
        rgb = self.pixels[flat].float() / 255.0
        return RayBundle(origins=origins, dirs=dirs, image_idx=img, rgb=rgb)

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> RayBundle:
        pick = torch.randint(self.num_rays, (batch_size,), generator=generator).to(self.device)
        return self.rays_at(self.valid[pick])

    def image_rays(self, index: int, columns: slice | None = None) -> RayBundle:
        """Every pixel of image `index` (masked ones included), row-major; optionally a column range."""
        h, w = self.sizes[index]
        grid = torch.arange(h * w, device=self.device).view(h, w)
        if columns is not None:
            grid = grid[:, columns]
        return self.rays_at(grid.reshape(-1) + self.image_start[index])

    def image(self, index: int) -> torch.Tensor:
        h, w = self.sizes[index]
        start = int(self.image_start[index])
        return self.pixels[start : start + h * w].view(h, w, 3).float() / 255.0

    def valid_mask(self, index: int) -> torch.Tensor:
        """[H, W] True where the pixel is a training ray (not a person)."""
        h, w = self.sizes[index]
        start = int(self.image_start[index])
        lo, hi = torch.searchsorted(self.valid, torch.tensor([start, start + h * w], device=self.valid.device)).tolist()
        sel = self.valid[lo:hi] - start  # `valid` ascends: image by image, pixel by pixel
        m = torch.zeros(h * w, dtype=torch.bool, device=self.device)
        m[sel] = True
        return m.view(h, w)


def sparse_depth_rays(dataset: RayDataset, tracks: SparseTracks, config: SparseDepthConfig | None = None) -> DepthRays:
    """One depth ray per observation of a well-triangulated SfM point by a training image, where the point lies in
    the scene box, in front of the camera, inside the image and off the person mask (a point on an actor is no
    surface of the set)."""
    cfg = config or SparseDepthConfig()
    good = (tracks.track_lengths() >= cfg.min_track_length) & (tracks.errors <= cfg.max_error_px)
    lo, hi = dataset.scene_box.model_aabb()
    model_points = dataset.scene_box.world_to_model(tracks.points)
    good &= np.all((model_points > lo) & (model_points < hi), axis=1)
    row_of = {n: i for i, n in enumerate(tracks.image_names)}
    origins, dirs, depth = [], [], []
    for i, name in enumerate(dataset.names):
        row = row_of.get(name)
        if row is None:
            continue
        pts = tracks.points[tracks.obs_point[(tracks.obs_image == row) & good[tracks.obs_point]]]
        c2w = dataset.c2w[i].cpu().numpy().astype(np.float64)
        uv, z = project(dataset.K[i].cpu().numpy(), c2w, pts)
        h, w = dataset.sizes[i]
        with np.errstate(invalid="ignore"):
            ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        pts, uv = pts[ok], uv[ok].astype(np.int64)
        pts = pts[dataset.valid_mask(i).cpu().numpy()[uv[:, 1], uv[:, 0]]]
        offset = pts - c2w[:3, 3]
        dist = np.linalg.norm(offset, axis=1)
        origins.append(np.repeat(dataset.scene_box.world_to_model(c2w[:3, 3])[None], len(pts), axis=0))
        dirs.append(offset / dist[:, None])
        depth.append(dist / dataset.scene_box.scale)
    if not depth:
        return DepthRays(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0))
    return DepthRays(*(torch.as_tensor(np.concatenate(a), dtype=torch.float32) for a in (origins, dirs, depth)))


def _as_rgb8(im: np.ndarray) -> np.ndarray:
    if im.dtype != np.uint8:
        im = np.clip(np.asarray(im, dtype=np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if im.ndim != 3 or im.shape[2] != 3:
        raise InputError(f"images must be HxWx3, got {im.shape}")
    return np.ascontiguousarray(im)


def find_image(folder: Path, name: str) -> Path | None:
    """`name` itself, or a file with the same stem and a known image suffix."""
    direct = folder / name
    if direct.is_file():
        return direct
    stem = Path(name).stem
    for suffix in IMAGE_SUFFIXES:
        cand = (folder / name).with_name(stem + suffix)
        if cand.is_file():
            return cand
    return None


def read_rgb(path: Path) -> np.ndarray:
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if im is None:
        raise InputError(f"cannot decode image {path}")
    return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def read_mask(path: Path, size_wh: tuple[int, int], dilate_px: int) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"cannot decode mask {path}")
    # Area resampling then `> 0`: a pixel touched by a person at full resolution is dropped.
    m = cv2.resize((m > 127).astype(np.float32), size_wh, interpolation=cv2.INTER_AREA) > 0
    if dilate_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        m = cv2.dilate(m.astype(np.uint8), kernel) > 0
    return m


def load_dataset(
    cameras: CamerasFile,
    image_dir: Path,
    scene_box: SceneBox,
    names: Sequence[str] | None = None,
    mask_dir: Path | None = None,
    mask_names: Mapping[str, str | None] | None = None,
    config: DataConfig | None = None,
) -> RayDataset:
    """Registered frames (or `names`, in that order) from disk; masks keyed by `mask_names` or the image stem."""
    cfg = config or DataConfig()
    frames = cameras.by_name()
    wanted = list(names) if names is not None else [f.image_name for f in cameras.registered()]
    images, Ks, c2ws, masks = [], [], [], []
    for name in wanted:
        frame = frames.get(name)
        if frame is None or not frame.registered or frame.camtoworld is None:
            raise InputError(f"frame {name} is not a registered camera")
        path = find_image(Path(image_dir), name)
        if path is None:
            raise MissingArtifact(f"image {name} not found in {image_dir}")
        im = read_rgb(path)
        h0, w0 = im.shape[:2]
        dst = (max(1, round(w0 / cfg.downscale)), max(1, round(h0 / cfg.downscale)))
        if dst != (w0, h0):
            im = cv2.resize(im, dst, interpolation=cv2.INTER_AREA)
        # K belongs to the frame's stated size, which need not be the file's.
        K = downscale_intrinsics(frame.K(), (frame.width, frame.height), dst)
        mask = _mask_for(name, mask_dir, mask_names, dst, cfg) if cfg.use_masks else None
        im, mask = undistort_view(im, mask, K, frame.dist_coeffs())  # lens distortion off: the rays are pinhole
        Ks.append(K)
        c2ws.append(frame.c2w())
        images.append(im)
        masks.append(mask)
    return RayDataset(images, np.stack(Ks), np.stack(c2ws), wanted, scene_box, masks)


def _mask_for(
    name: str,
    mask_dir: Path | None,
    mask_names: Mapping[str, str | None] | None,
    size_wh: tuple[int, int],
    cfg: DataConfig,
) -> np.ndarray | None:
    if mask_dir is None:
        return None
    key = (mask_names or {}).get(name) or Path(name).stem + ".png"
    path = find_image(Path(mask_dir), key)
    return None if path is None else read_mask(path, size_wh, cfg.mask_dilate_px)
