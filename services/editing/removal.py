"""Person removal: the track's pixels in one frame (its fitted body projected, with the segmentation's person
pixels around it, dilated) filled with the set seen by that frame's camera, faded into the frame at the border.
People nearer the camera than the removed person (depth order from the fitted meshes) are kept. Pixels of a
person standing behind the removed one are filled with the set: nothing there says how that person looks.

The set behind the person comes first from other frames that saw it directly (within a shot the people move and
the camera does not; recurring cameras see the same set again): each hole pixel's set point (the NeRF's depth)
is projected into those frames and their pixel is taken where no person of theirs covers it and, from another
viewpoint, their own set depth agrees. Only where no frame saw the set is the NeRF's render used. Every source's
colour is scaled per channel to the frame's own set pixels around the hole."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from services.editing.layers import (
    SetRenderer,
    Window,
    mask_window,
    people_depths,
    render_where,
    shrink_mask,
)
from services.editing.meshes import Mesh
from services.editing.set_depth import complete_depth, window_rays
from services.humans.skeleton import BONES, TORSO
from services.nerf.export import CameraRender
from services.persons.masker import dilate_mask
from shared.contracts.boxes import Box
from shared.contracts.editing import RemovalFill
from shared.synthetic.render import PinholeCamera, sample_image

SEGMENTATION_REACH_PX = 12  # without detections: segmentation pixels this close to the projected body belong to it
BOX_MARGIN = 0.1  # a person's segmented pixels may lie this far (a fraction of its size) outside its detection box
BONE_PX = 3  # the detected skeleton's bones drawn this thick, for which person a segmented pixel belongs to
TIE_PX = 1.0  # within this of a farther person's cue, the nearer person takes a pixel (it hides the other)
MIN_CUE_JOINTS = 4  # fewer joints seen than this: the fitted body says where the person is
TORSO_RING = (5, 6, 12, 11)  # shoulders and hips around the torso
RING_PX = 12  # the window is grown by this much around the fill: the frame's own set pixels there set the colour
MIN_RING_PX = 30  # fewer matched ring pixels than this: no colour gain can be fitted
PARALLAX_PX = 1.0  # two viewpoints whose parallax stays under this see the same surfaces: no depth check needed
SOURCE_DEPTH_DOWNSCALE = 4.0  # a source's set depth (for the agreement check) is rendered at 1/4 resolution
CORNER_DOWNSCALE = 2.0  # the window away from the fill is rendered this much coarser than the fill
SOURCE_BAND_PX = 64  # the source depth's bands (16 rendered rows): narrower ones cost more in calls than they save
NEAR = 0.05


@dataclass(frozen=True)
class RemovalMask:
    hole: np.ndarray  # bool [H, W]: pixels replaced by the set
    kept: np.ndarray  # bool [H, W]: pixels of other people in front of the removed one, never replaced
    people: np.ndarray  # bool [H, W]: any person of the frame (fitted bodies, the segmentation), grown a little


@dataclass(frozen=True)
class SourceView:
    """Another frame of the episode that may see the set behind the removed person."""

    camera: PinholeCamera
    person: Callable[[], np.ndarray | None]  # bool [h, w]: its people (the ingest's mask; None: unreadable, not used)
    image: Callable[[], np.ndarray]  # its uint8 RGB pixels, read only where the frame gives any
    same_shot: bool


@dataclass(frozen=True)
class RemovalResult:
    image: np.ndarray  # uint8 [H, W, 3]
    mask: RemovalMask
    fill: np.ndarray  # float [H, W] in [0, 1]: weight of the fill in each pixel
    from_frames: np.ndarray  # bool [H, W]: fill pixels taken from other frames (the rest: the NeRF render)
    inpainted: np.ndarray  # bool [H, W]: fill pixels inpainted (no frame saw the set there, nor the NeRF)
    sources_used: int  # frames that gave pixels


@dataclass(frozen=True)
class PersonOutline:
    """A fitted person as the frame's own 2D detection saw it (humans.json): where its segmented pixels may lie."""

    box: tuple[float, float, float, float]  # x0, y0, x1, y1, pixels
    keypoints: np.ndarray  # [J, 3] x, y, confidence (0: not seen), pixels


def boxes_mask(shape: tuple[int, int], boxes: list[tuple[float, float, float, float]],
               margin: float = BOX_MARGIN) -> np.ndarray:
    """bool [H, W]: inside any of the boxes (x0, y0, x1, y1, pixels), each grown by `margin` of its size."""
    out = np.zeros(shape, bool)
    for box in boxes:
        c0, r0, c1, r1 = _grown_pixels(box, margin, shape)
        out[r0:r1, c0:c1] = True
    return out


def _grown_pixels(box: tuple[float, float, float, float], margin: float, shape: tuple[int, int]
                  ) -> tuple[int, int, int, int]:
    """The pixels (x0, y0, x1, y1, x1/y1 exclusive, inside the image) of the box grown by `margin` of its size."""
    x0, y0, x1, y1 = box
    return Box(x0=x0, y0=y0, x1=x1, y1=y1).grown(margin, per_axis=True).pixel_bounds(shape[1], shape[0])


def outline_cue(shape: tuple[int, int], outline: PersonOutline, body: np.ndarray) -> np.ndarray:
    """bool [H, W]: where the person is in the image: its detected skeleton (bones, the torso filled) where enough
    joints were seen, else its fitted body's silhouette (a fitted body may lie off the person in the image; the
    detection is on it)."""
    seen = outline.keypoints[:, 2] > 0
    if seen.sum() < MIN_CUE_JOINTS:
        return body
    canvas = np.zeros(shape, np.uint8)
    xy = [(round(x), round(y)) for x, y in outline.keypoints[:, :2].tolist()]
    if seen[list(TORSO)].all():
        cv2.fillConvexPoly(canvas, np.array([xy[j] for j in TORSO_RING], np.int32), 1)
    for a, b in BONES:
        if seen[a] and seen[b]:
            cv2.line(canvas, xy[a], xy[b], 1, BONE_PX)
    for j in np.flatnonzero(seen):
        cv2.circle(canvas, xy[j], BONE_PX, 1, -1)
    return canvas > 0


def mask_owners(segmented: np.ndarray, bodies: np.ndarray, outlines: list[PersonOutline],
                distances: list[float]) -> np.ndarray:
    """int [H, W]: for each segmented person pixel the fitted person it belongs to: the one nearest in the image
    (its `outline_cue`) among those whose detection box (grown by BOX_MARGIN) holds the pixel, a person nearer the
    camera (`distances`) taking the pixel within TIE_PX of a farther one (it hides the other there); -1 where no
    box holds the pixel (a person nobody fitted) and off the mask. `bodies`: bool [H, W, P], the fitted bodies'
    silhouettes."""
    h, w = segmented.shape
    owners = np.full((h, w), -1, np.int64)
    if not outlines or not segmented.any():
        return owners
    best = np.full((h, w), np.inf, np.float32)
    for p in sorted(range(len(outlines)), key=lambda q: -distances[q]):  # the farthest first
        c0, r0, c1, r1 = _grown_pixels(outlines[p].box, BOX_MARGIN, (h, w))
        if c0 >= c1 or r0 >= r1:
            continue
        cue = outline_cue((h, w), outlines[p], bodies[..., p])
        if not cue.any():
            continue
        dist = cv2.distanceTransform((~cue).astype(np.uint8), cv2.DIST_L2, 3)
        inside = np.zeros((h, w), bool)
        inside[r0:r1, c0:c1] = True
        taken = inside & segmented & (dist <= best + TIE_PX)
        best[taken] = np.minimum(best[taken], dist[taken])
        owners[taken] = p
    return owners


def removal_mask(camera: PinholeCamera, meshes: list[Mesh], target: int, person_mask: np.ndarray | None,
                 dilate_px: int, outlines: list[PersonOutline] | None = None, mask_grown_px: int = 0
                 ) -> RemovalMask:
    """The hole for `meshes[target]`: its fitted body and, from `person_mask` (bool, every person of the frame,
    grown by `mask_grown_px` past them), its segmented pixels: those `outlines` (each fitted person's detection)
    give it, else the pixels near its body. Pixels of people nearer the camera (their bodies, and their segmented
    pixels by `outlines`) are kept."""
    depths = people_depths(camera, meshes)
    own_depth = depths[..., target]
    body = np.isfinite(own_depth)
    others = np.delete(depths, target, axis=-1).min(axis=-1, initial=np.inf)
    kept = others < own_depth  # another person is nearer (or the removed one is not there at all)
    hole = body.copy()
    people = np.isfinite(depths).any(axis=-1)
    if person_mask is not None and outlines is not None:
        distance = [float(np.median(d[np.isfinite(d)])) if np.isfinite(d).any() else np.inf
                    for d in np.moveaxis(depths, -1, 0)]
        owners = mask_owners(shrink_mask(person_mask, mask_grown_px), np.isfinite(depths), outlines, distance)
        hole |= owners == target
        kept |= np.isin(owners, [q for q in range(len(meshes)) if q != target and distance[q] < distance[target]])
    elif person_mask is not None:
        hole |= person_mask & (dilate_mask(body, SEGMENTATION_REACH_PX + dilate_px) > 0)
    if person_mask is not None:
        people |= person_mask
    hole = (dilate_mask(hole, dilate_px) > 0) & ~kept
    return RemovalMask(hole=hole, kept=kept, people=dilate_mask(people, dilate_px) > 0)


def feather_weights(hole: np.ndarray, kept: np.ndarray, feather_px: int) -> np.ndarray:
    """1 in the hole, falling linearly to 0 over `feather_px` outside it; 0 on kept pixels."""
    if feather_px <= 0:
        weight = hole.astype(float)
    else:
        outside = cv2.distanceTransform((~hole).astype(np.uint8), cv2.DIST_L2, 3)
        weight = np.clip(1.0 - outside / (feather_px + 1.0), 0.0, 1.0)
    return np.where(kept, 0.0, weight)


def channel_gain(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-channel gain taking `source` colours [N, 3] to `target`'s: the median ratio (robust to the few pixels
    where the two disagree: a person the mask missed, an edge), over pixels neither dark nor saturated."""
    s, t = source.astype(float), target.astype(float)
    ok = (s > 8) & (t > 8) & (s < 250) & (t < 250)
    return np.array([float(np.median(t[ok[:, c], c] / s[ok[:, c], c])) if ok[:, c].sum() >= MIN_RING_PX else 1.0
                     for c in range(3)])


def viewpoint_order(camera: PinholeCamera, point: np.ndarray, cameras: list[PinholeCamera],
                    same_shot: list[bool]) -> list[int]:
    """Indices of the `cameras` that have `point` in front of them, the smallest parallax with `camera` first (1
    degree bins), the same shot first within a bin (its light is the frame's). A camera need not see `point` (the
    person) itself: the set behind the person lies farther along the ray, and another viewpoint sees it elsewhere."""
    ray = point - camera.centre
    order = []
    for i, cam in enumerate(cameras):
        _, z = cam.project(point[None])
        if z[0] <= NEAR:
            continue
        other = point - cam.centre
        cos = ray @ other / max(np.linalg.norm(ray) * np.linalg.norm(other), 1e-12)
        order.append((round(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))), not same_shot[i], i))
    return [i for *_, i in sorted(order)]


def _window_points(camera: PinholeCamera, window: Window, depth: np.ndarray) -> np.ndarray:
    """[h, w, 3] world points of the window's pixel centres at z-depth `depth` (no surface: the median depth)."""
    z = np.where(depth > 0, depth, np.median(depth[depth > 0]))
    return camera.centre + window_rays(camera, window) * z[..., None]


def _sample(image: np.ndarray, uv: np.ndarray, interpolation: int) -> np.ndarray:
    """`image` at pixel coordinates uv [N, 2] (pixel centres at +0.5)."""
    return sample_image(image, uv[:, 0] - 0.5, uv[:, 1] - 0.5, interpolation)


def _depth_agrees(render: SetRenderer, source: PinholeCamera, uv: np.ndarray, z: np.ndarray, tolerance: float,
                  completed: np.ndarray) -> np.ndarray:
    """Whether the source's own set depth (NeRF, rendered around `uv`) is the warped points' depth `z`; for a
    `completed` point (its depth from the set's planes: the NeRF has no surface there) also where the source's
    NeRF has none either (nothing the NeRF holds stands in front of it there)."""
    lo, hi = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int) + 1
    window = (max(lo[0], 0), max(lo[1], 0), min(hi[0], source.width), min(hi[1], source.height))
    local = uv - np.array(window[:2])
    wanted = np.zeros((window[3] - window[1], window[2] - window[0]), bool)
    cols = np.clip(np.floor(local[:, 0]).astype(int), 0, wanted.shape[1] - 1)
    wanted[np.clip(np.floor(local[:, 1]).astype(int), 0, wanted.shape[0] - 1), cols] = True
    seen = render_where(render, source, window, wanted, SOURCE_DEPTH_DOWNSCALE, SOURCE_BAND_PX)[0].depth
    d = _sample(seen, local, cv2.INTER_NEAREST)[:, 0]
    return ((d > 0) & (np.abs(d - z) <= tolerance * z)) | ((d <= 0) & completed)


def frames_fill(camera: PinholeCamera, frame_rgb: np.ndarray, window: Window, depth: np.ndarray, need: np.ndarray,
                ring: np.ndarray, sources: list[SourceView], render: SetRenderer, fill: RemovalFill,
                completed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """The set at the window's `need` pixels from the `sources` (in that order of preference): [h, w, 3] float
    colour (the per-pixel median of the first `fill.samples` sources that see the set there), [h, w] bool where
    any did, and how many sources gave pixels. `depth`: the window's set z-depth; `ring`: the frame's own set
    pixels the colour is matched to; `completed`: [h, w] bool, pixels whose depth the set's planes gave (no NeRF
    surface there)."""
    x0, y0, x1, y1 = window
    out = np.zeros((y1 - y0, x1 - x0, 3))
    if not need.any() or not (depth > 0).any() or fill.source_frames == 0:
        return out, np.zeros(need.shape, bool), 0
    points = _window_points(camera, window, depth)
    used_px = need | ring
    pts = points[used_px]
    at_need, at_ring = need[used_px], ring[used_px]
    was_completed = np.zeros(len(pts), bool) if completed is None else completed[used_px]
    target_ring = frame_rgb[y0:y1, x0:x1][ring]
    samples: list[np.ndarray] = []
    count = np.zeros(int(at_need.sum()), int)
    checked = 0
    for src in sources:
        if len(samples) == fill.source_frames or (count >= fill.samples).all():
            break
        cam = src.camera
        uv, z = cam.project(pts)
        ok = (z > NEAR) & (uv[:, 0] >= 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 0] <= cam.width - 0.5) & \
             (uv[:, 1] <= cam.height - 0.5)
        if not ok.any():
            continue
        person = src.person()  # read only for a frame that sees any of the points
        if person is None:
            continue
        free = dilate_mask(person, fill.person_margin_px) == 0
        ok[ok] = _sample(free.astype(np.uint8), uv[ok], cv2.INTER_NEAREST)[:, 0] > 0
        wanted = ok[at_need] & (count < fill.samples)
        if not wanted.any():
            continue
        baseline_px = cam.K[0, 0] * np.linalg.norm(cam.centre - camera.centre) / np.maximum(z[ok], NEAR)
        if baseline_px.max() > PARALLAX_PX:  # another viewpoint: what it sees there may be something else
            if checked == fill.checked_frames:
                continue
            checked += 1
            check = np.zeros_like(ok)  # the wanted pixels only: the ring's colour is matched robustly
            check[np.flatnonzero(at_need)[wanted]] = True
            ok[check] = _depth_agrees(render, cam, uv[check], z[check], fill.depth_tolerance, was_completed[check])
            wanted = ok[at_need] & (count < fill.samples)
            if not wanted.any():
                continue
        colour = np.zeros((len(pts), 3))
        colour[ok] = _sample(src.image(), uv[ok], cv2.INTER_LINEAR).astype(float)
        ring_ok = ok[at_ring]
        if fill.colour_match:
            if ring_ok.sum() >= MIN_RING_PX:
                colour *= channel_gain(colour[at_ring][ring_ok], target_ring[ring_ok])
            elif not src.same_shot:  # another shot's light, and nothing to match it to
                continue
        taken = np.full((len(count), 3), np.nan)
        taken[wanted] = colour[at_need][wanted]
        samples.append(taken)
        count += wanted
    covered = np.zeros(need.shape, bool)
    if samples:
        have = count > 0
        with np.errstate(all="ignore"):
            median = np.nanmedian(np.stack(samples)[:, have], axis=0)
        idx = np.argwhere(need)[have]
        out[idx[:, 0], idx[:, 1]] = median
        covered[idx[:, 0], idx[:, 1]] = True
    return out, covered, len(samples)


def remove_person(frame_rgb: np.ndarray, camera: PinholeCamera, meshes: list[Mesh], target: int,
                  render: SetRenderer, person_mask: np.ndarray | None = None, dilate_px: int = 6,
                  feather_px: int = 4, render_downscale: float = 1.0, sources: list[SourceView] = (),
                  fill: RemovalFill | None = None, outlines: list[PersonOutline] | None = None,
                  mask_grown_px: int = 0, set_points: np.ndarray | None = None) -> RemovalResult:
    """The frame with person `target` replaced by the set: from the `sources` (other frames, best first) where
    they saw it, else the NeRF, else (where the NeRF has no surface) inpainted from the set's pixels around; the
    set is rendered only around the hole (at 1/`render_downscale` of the frame's resolution). `outlines`: each
    fitted person's detection, to tell whose segmented pixels in `person_mask` are whose. `set_points`: world
    points of the set (the SfM points) that, with the NeRF's surface around the hole, give the hole a depth where
    the NeRF has none (`fill.depth_planes`)."""
    fill = fill or RemovalFill()
    mask = removal_mask(camera, meshes, target, person_mask, dilate_px, outlines, mask_grown_px)
    weight = feather_weights(mask.hole, mask.kept, feather_px)
    out = frame_rgb.copy()
    from_frames = np.zeros(weight.shape, bool)
    inpainted = np.zeros(weight.shape, bool)
    window = mask_window(weight > 0, RING_PX)
    used = 0
    if window is not None:
        x0, y0, x1, y1 = window
        # the set within RING_PX of the fill at 1/render_downscale, the rest of the window (its colour and surface
        # only set the colour gain and the depth planes) at half that
        around = (dilate_mask(weight > 0, RING_PX) > 0)[y0:y1, x0:x1]
        view, rendered = render_where(render, camera, window, around, render_downscale)
        if not rendered.all():
            rest = render_where(render, camera, window, ~rendered, CORNER_DOWNSCALE * render_downscale)[0]
            view = CameraRender(rgb=np.where(rendered[..., None], view.rgb, rest.rgb),
                                depth=np.where(rendered, view.depth, rest.depth))
        w = weight[y0:y1, x0:x1]
        ring = (w == 0) & ~mask.people[y0:y1, x0:x1]
        need = w > 0
        frame = frame_rgb[y0:y1, x0:x1]
        colour = view.rgb.astype(float)
        if fill.colour_match and ring.sum() >= MIN_RING_PX:
            colour *= channel_gain(colour[ring], frame[ring])
        depth, completed = view.depth, None
        if fill.depth_planes > 0:
            depth = complete_depth(camera, window, view.depth, need & (view.depth <= 0), ring, set_points,
                                   max_planes=fill.depth_planes)
            completed = (depth > 0) & (view.depth <= 0)
        warped, covered, used = frames_fill(camera, frame_rgb, window, depth, need, ring, list(sources),
                                            render, fill, completed)
        colour[covered] = warped[covered]
        # the last resort, where no frame saw the set and the NeRF has no surface there (or `unseen` asks for it)
        last = need & ~covered & ((view.depth <= 0) if fill.unseen == "nerf" else True)
        if last.any():
            colour = np.where(last[..., None], inpaint_from_set(np.where(need[..., None], colour, frame), last,
                                                                mask.people[y0:y1, x0:x1] & ~need), colour)
        from_frames[y0:y1, x0:x1] = covered
        inpainted[y0:y1, x0:x1] = last
        out[y0:y1, x0:x1] = np.clip(np.rint(frame * (1 - w[..., None]) + colour * w[..., None]), 0, 255
                                    ).astype(np.uint8)
    return RemovalResult(image=out, mask=mask, fill=weight, from_frames=from_frames, inpainted=inpainted,
                         sources_used=used)


def inpaint_from_set(image: np.ndarray, hole: np.ndarray, people: np.ndarray) -> np.ndarray:
    """Telea inpainting of `hole` (float or uint8 RGB) that takes nothing from the `people` pixels around it: they
    are inpainted with it and left out (uint8)."""
    known = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return telea_baseline(known, hole | people)


def telea_baseline(frame_rgb: np.ndarray, hole: np.ndarray, radius: int = 5) -> np.ndarray:
    """OpenCV's Telea inpainting of the same hole: the 2D baseline the 3D fill is measured against."""
    return cv2.inpaint(np.ascontiguousarray(frame_rgb), hole.astype(np.uint8) * 255, radius, cv2.INPAINT_TELEA)
