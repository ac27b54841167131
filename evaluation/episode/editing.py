"""Scoring edits against a generated episode's truth: the set alone as the generator renders it (the answer to a
person removal), the true actors' meshes and set depth (the answer to an object insertion), PSNR inside a mask
and mask IoU."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from services.editing.layers import SetRenderer
from services.editing.meshes import Mesh
from services.humans.body.interface import BodyModel, BodyParams
from services.nerf.export import CameraRender
from shared.contracts.synthetic_truth import SyntheticTruth, TruthFrame
from shared.geometry.similarity import Similarity
from shared.synthetic.render import PinholeCamera, SceneRenderer


def _set_only(renderer: SceneRenderer, truth: SyntheticTruth, camera: PinholeCamera):
    """The generator's render of the set alone (no people) at the episode's supersampling, colour not truncated."""
    return renderer.render(camera, (), supersample=int(truth.config.get("supersample", 2)))


def _truncated(rgb: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
    """The colour times per-channel `gains`, truncated to 8 bits as the generator writes frames."""
    return np.clip(rgb * (np.ones(3) if gains is None else np.asarray(gains, float)), 0, 255).astype(np.uint8)


def truth_set_renderer(truth: SyntheticTruth, gains: np.ndarray | None = None) -> SetRenderer:
    """The generator's own renderer of the set alone, its colour times `gains` (per channel: the shot's light,
    `frame_light`)."""
    renderer = SceneRenderer(truth.set)

    def render(K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> CameraRender:
        out = _set_only(renderer, truth, PinholeCamera(np.asarray(K, float), np.asarray(c2w, float), width, height))
        return CameraRender(rgb=_truncated(out.rgb, gains), depth=out.static_depth)

    return render


def sfm_truth_renderer(truth: SyntheticTruth, sim: Similarity, gains: np.ndarray | None = None) -> SetRenderer:
    """The generator's set (times `gains`) seen through cameras of the SfM world (`sim`: SfM -> truth), depth in
    SfM units: a perfect NeRF in the estimated cameras, to tell the cameras' error from the NeRF's."""
    render = truth_set_renderer(truth, gains)

    def in_sfm(K: np.ndarray, c2w: np.ndarray, width: int, height: int) -> CameraRender:
        out = render(K, sim.apply_c2w(np.asarray(c2w, float)), width, height)
        return CameraRender(rgb=out.rgb, depth=(out.depth / sim.scale).astype(np.float32))

    return in_sfm


def lit_set_image(truth: SyntheticTruth, camera: PinholeCamera, image: np.ndarray, person_free: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The frame's true set-only image (uint8 RGB), rendered once: the unlit set, the shot's light fitted to
    `image` over `person_free` pixels (`frame_light`), applied; and that light (per-channel gains)."""
    rgb = _set_only(SceneRenderer(truth.set), truth, camera).rgb
    gains = frame_light(image, _truncated(rgb), person_free)
    return _truncated(rgb, gains), gains


def truth_camera(truth: SyntheticTruth, image_name: str) -> PinholeCamera:
    return PinholeCamera.from_frame(truth.cameras.by_name()[image_name])


def frame_labels(truth_dir: Path, frame: TruthFrame) -> np.ndarray:
    """uint8 [H, W]: 0 where no person covers most of the pixel, else 1 + the person's index in the frame."""
    return cv2.imread(str(Path(truth_dir) / frame.labels), cv2.IMREAD_GRAYSCALE)


def frame_set_depth(truth_dir: Path, frame: TruthFrame) -> np.ndarray:
    if frame.set_depth is None:
        raise ValueError(f"the truth of {frame.image_name} has no set depth (write_set_depth was off)")
    return np.load(Path(truth_dir) / frame.set_depth)


def frame_light(image: np.ndarray, set_rgb: np.ndarray, person_free: np.ndarray) -> np.ndarray:
    """Per-channel gain of the shot's light (the generator draws one per shot and does not record it): least
    squares of the frame against the unlit set over the pixels no person touches."""
    m = person_free & np.all(image < 255, axis=-1)
    a = set_rgb[m].astype(float)
    b = image[m].astype(float) + 0.5  # the generator truncates
    return (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-9)


def truth_people(truth: SyntheticTruth, frame: TruthFrame, body: BodyModel) -> list[Mesh]:
    """The true actors' meshes of a frame (their anny parameters through the body model), in truth order."""
    if not frame.people:
        return []
    t = lambda rows: torch.tensor(np.asarray(rows, np.float64), dtype=body.dtype)  # noqa: E731
    params = BodyParams(t([p.body.pose for p in frame.people]), t([p.body.orient for p in frame.people]),
                        t([p.body.transl for p in frame.people]), t([p.body.phenotype for p in frame.people]))
    with torch.no_grad():
        verts = body(params, "full").vertices.double().numpy()
    faces = np.asarray(body.faces, np.int64)
    return [(v, faces) for v in verts]


def psnr_inside(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """PSNR (dB, peak 255) of two uint8 images over the mask's pixels."""
    diff = a[mask].astype(float) - b[mask].astype(float)
    mse = float(np.mean(diff**2)) if diff.size else float("nan")
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def blurred_to(image: np.ndarray, downscale: float) -> np.ndarray:
    """`image` brought down to 1/`downscale` of its size and back (area, then bilinear): the detail a model of
    that resolution can hold at best."""
    if downscale <= 1.0:
        return image
    h, w = image.shape[:2]
    small = cv2.resize(image, (max(1, round(w / downscale)), max(1, round(h / downscale))), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def low_frequency_share(a: np.ndarray, b: np.ndarray, mask: np.ndarray, sigma_px: float = 8.0) -> float:
    """The share of the squared difference of two images over `mask` that is smooth (a Gaussian of `sigma_px`
    over the masked difference): a colour / light error, not missing detail or misplaced edges."""
    d = (a.astype(float) - b.astype(float)) * mask[..., None]
    m = cv2.GaussianBlur(mask.astype(float), (0, 0), sigma_px)
    low = cv2.GaussianBlur(d, (0, 0), sigma_px) / np.maximum(m, 1e-6)[..., None]
    total = float((d[mask] ** 2).sum())
    return float((low[mask] ** 2).sum() / total) if total > 0 else 0.0


def depth_split(depth: np.ndarray, true_depth: np.ndarray, mask: np.ndarray, tolerance: float = 0.1
                ) -> dict[str, float]:
    """Over `mask`: the share of pixels whose (NeRF) depth is nearer than the truth by more than `tolerance` (fog,
    floaters), farther, or missing (no surface), and the median relative error."""
    d, t = depth[mask].astype(float), true_depth[mask].astype(float)
    known = t > 0
    d, t = d[known], t[known]
    if not len(t):
        return {"nearer": float("nan"), "farther": float("nan"), "missing": float("nan"), "median_rel": float("nan")}
    rel = np.where(d > 0, d / t - 1.0, np.nan)
    return {"nearer": float(np.mean(rel < -tolerance)), "farther": float(np.mean(rel > tolerance)),
            "missing": float(np.mean(d <= 0)), "median_rel": float(np.nanmedian(np.abs(rel))) if (d > 0).any()
            else float("nan")}


def seen_elsewhere(truth: SyntheticTruth, truth_dir: Path, frame: TruthFrame, hole: np.ndarray,
                   tolerance: float = 0.02, maps: dict[str, tuple[np.ndarray, np.ndarray]] | None = None
                   ) -> dict[str, float]:
    """The ceiling of a removal's fill from other frames: the share of `hole`'s pixels whose true set point (the
    frame's true camera and set depth) another frame of the episode saw directly (inside its image, its own true set
    depth there within `tolerance`, no person over it), over all frames and over those of the same shot. What no
    frame saw is known to no method that works from the footage. `maps`: the frames' (set depth, labels) read so
    far, by image name, filled as they are read (one dict over a run's removals reads each frame once)."""
    maps = {} if maps is None else maps
    from services.editing.set_depth import window_rays

    cameras = truth.cameras.by_name()

    def truth_maps(f: TruthFrame) -> tuple[np.ndarray, np.ndarray]:
        if f.image_name not in maps:
            maps[f.image_name] = frame_set_depth(truth_dir, f), frame_labels(truth_dir, f)
        return maps[f.image_name]

    camera = PinholeCamera.from_frame(cameras[frame.image_name])
    h, w = hole.shape
    depth = truth_maps(frame)[0]
    known = hole & (depth > 0)
    if not known.any():
        return {"seen_share": 0.0, "seen_same_shot_share": 0.0}
    points = (camera.centre + window_rays(camera, (0, 0, w, h)) * depth[..., None])[known]
    seen, same = np.zeros(len(points), bool), np.zeros(len(points), bool)
    for other in truth.frames:
        if other.image_name == frame.image_name or other.set_depth is None:
            continue
        cam = PinholeCamera.from_frame(cameras[other.image_name])
        uv, z = cam.project(points)
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (col >= 0) & (row >= 0) & (col < cam.width) & (row < cam.height)
        if not inside.any():
            continue
        d, labels = truth_maps(other)
        ok = np.zeros(len(points), bool)
        r, c = row[inside], col[inside]
        ok[inside] = (np.abs(d[r, c] - z[inside]) <= tolerance * z[inside]) & (labels[r, c] == 0)
        seen |= ok
        if other.shot == frame.shot:
            same |= ok
    n = float(hole.sum())  # over the whole hole, as the product's share of it from frames (no true depth: unseen)
    return {"seen_share": float(seen.sum() / n), "seen_same_shot_share": float(same.sum() / n)}
