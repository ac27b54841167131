"""NeRF-W on in-the-wild photos (hloc's Sacre Coeur set: 10 photos, other cameras, times, light, people).

Our SfM stage (ingest + person masks + COLMAP) registers the photos; its output folder is cached under
--work, so reruns skip it. NeRF-W (transient field on) trains on the registered views for --steps steps,
then the benchmark writes images under --out and measures:
  (a) appearance: one view under its own embedding and under the embeddings of the darkest and the
      brightest other photo, side by side, with the mean colour of each render;
  (b) transients: for the photo with the most person-mask pixels, original | static render | transient
      render | transient opacity | uncertainty β;
  (c) are the people gone from the static render? The person detector and segmenter (services/persons)
      run on the original and on the static render at the render's resolution (boxes and person pixels),
      and the mean transient opacity and β inside vs outside the ingest person mask.
By default the person masks are NOT used in training (--train-masks uses them): the transient field
must explain the people itself, which is what (c) checks.

    python -m bench.nerf.sacre_coeur --threads 1 --steps 3000
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import torch

from bench.common import RESULTS, ensure_sfm, write_result
from bench.nerf.fox import PrintContext
from services.nerf.config import NerfStageConfig
from services.nerf.data import DataConfig, RayDataset, load_dataset
from services.nerf.inspect import ImageLayers, inside_outside_mean, render_appearance_swap, render_layers
from services.nerf.trainer import TrainerConfig, load_model, train
from services.nerf.views import count_mask_pixels
from services.persons.detector import DetectorConfig, PersonDetector
from services.persons.segmentation import PersonSegmenter, SegmentationConfig, segments_to_mask
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.scene import SceneBox

REPO = Path(__file__).resolve().parents[2]
IMAGES = REPO.parent / "shared" / "data" / "sacre_coeur" / "datasets" / "sacre_coeur" / "mapping"


def mask_names_of(sfm_out: Path) -> dict[str, str | None]:
    index = FrameIndex.model_validate_json((sfm_out / keys.FRAMES_INDEX).read_text())
    return {f.image_name: f.mask_name for f in index.frames}


def to_u8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB uint8 of `values` scaled from [lo, hi] through the inferno map."""
    scaled = np.clip((values - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    return cv2.cvtColor(cv2.applyColorMap(to_u8(scaled), cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)


def save_rgb(path: Path, image_rgb: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    return path


def labelled_strip(panels: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """Panels (RGB uint8, one size) side by side, each with its label on a bar above it."""
    out = []
    for label, img in panels:
        bar = np.full((22, img.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        out.append(np.concatenate([bar, img], axis=0))
    return np.concatenate(out, axis=1)


def people_in(image_rgb: np.ndarray, detector: PersonDetector, segmenter: PersonSegmenter,
              seg: SegmentationConfig, score_levels: tuple[float, ...]) -> dict:
    """Person boxes (with scores) and segmented person pixels (undilated) in one image."""
    boxes = detector.detect(image_rgb)
    mask = segments_to_mask(segmenter.segment(image_rgb, boxes), image_rgb.shape[:2], seg.threshold, seg.min_coverage)
    return {
        "boxes": [b.model_dump() for b in boxes],
        **{f"boxes_score_ge_{s:g}": sum(b.score >= s for b in boxes) for s in score_levels},
        "person_pixels": int((mask > 0).sum()),
        "person_pixel_share": float((mask > 0).mean()),
        "_mask": mask > 0,
    }


def train_nerf(cameras: CamerasFile, sfm_out: Path, names: list[str], masks: dict[str, str | None],
               args: argparse.Namespace, work: Path) -> tuple[RayDataset, SceneBox, TrainerConfig, dict]:
    stage = NerfStageConfig()
    points = read_ply_points(sfm_out / keys.SPARSE_POINTS)
    centres = np.array([cameras.by_name()[n].c2w()[:3, 3] for n in names])
    box = SceneBox.from_points(points, centres, stage.scene_box)
    data_cfg = DataConfig(downscale=args.downscale, use_masks=args.train_masks)
    data = load_dataset(cameras, sfm_out / keys.FRAMES_PREFIX, box, names=names,
                        mask_dir=sfm_out / keys.MASKS_PREFIX, mask_names=masks, config=data_cfg)
    config = stage.trainer.model_copy(update={
        "max_steps": args.steps, "time_budget_s": None, "device": args.device,
        "eval_interval": max(1, args.steps // 10), "checkpoint_interval": max(1, args.steps // 4)})
    ckpt = work / "nerf.pt"
    if args.fresh:
        ckpt.unlink(missing_ok=True)
    result = train(config, data, PrintContext("nerf"), ckpt)
    info = {"steps": result.steps, "train_seconds": result.wall_time_s, "final_train_psnr": result.final_psnr,
            "resumed_from_step": result.resumed_from_step, "curve": [p.model_dump() for p in result.curve],
            "checkpoint": str(ckpt)}
    return data, box, config, info


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=Path, default=IMAGES)
    ap.add_argument("--work", type=Path, default=RESULTS / "sacre_coeur" / "work", help="cached SfM output, checkpoint")
    ap.add_argument("--out", type=Path, default=RESULTS / "sacre_coeur", help="images")
    ap.add_argument("--json", default=None, help="results JSON (default bench/results/nerf_sacre_coeur.json)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-long-side", type=int, default=1024, help="ingest resizes the photos to this")
    ap.add_argument("--downscale", type=float, default=2.0, help="NeRF images: ingest frames / this")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--train-masks", action="store_true", help="drop person-mask pixels from training")
    ap.add_argument("--fresh", action="store_true", help="retrain even if --work holds a checkpoint")
    ap.add_argument("--view", default=None, help="image for the appearance swap (default: first registered)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)

    sfm_out = args.work / "sfm"
    options = {"ingest": {"max_long_side": args.max_long_side}, "sfm": {"num_threads": args.threads}}
    sfm_seconds = ensure_sfm(args.images, sfm_out, options)
    cameras = CamerasFile.model_validate_json((sfm_out / keys.CAMERAS).read_text())
    names = [f.image_name for f in cameras.registered()]
    masks = mask_names_of(sfm_out)
    print(f"SfM: {len(names)}/{len(cameras.frames)} registered"
          + ("" if sfm_seconds is None else f" in {sfm_seconds:.0f}s") + f"; training on {len(names)} views")

    data, box, config, training = train_nerf(cameras, sfm_out, names, masks, args, args.work)
    model, _ = load_model(Path(training["checkpoint"]), args.device)
    h, w = data.sizes[0]
    results: dict = {
        "images": str(args.images), "registered": names, "unregistered": [f.image_name for f in cameras.frames
                                                                            if not f.registered],
        "sfm_seconds": sfm_seconds, "threads": args.threads, "max_long_side": args.max_long_side,
        "downscale": args.downscale, "train_masks": args.train_masks, "scene_box": box.model_dump(),
        "training": training, "trainer_config": config.model_dump(),
        "sfm_report": json.loads((sfm_out / keys.SFM_REPORT).read_text()),
    }

    # (a) appearance swap: donors are the darkest and brightest other photos (mean luminance).
    view = names.index(args.view) if args.view else 0
    lum = {i: float(data.image(i).mean()) for i in range(len(names)) if i != view}
    donors = [min(lum, key=lum.get), max(lum, key=lum.get)]  # type: ignore[arg-type]
    swaps = render_appearance_swap(model, data, view, [view] + donors)
    panels = [("original", to_u8(data.image(view).cpu().numpy()))]
    panels += [(f"app: {'own' if d == view else Path(names[d]).stem}", to_u8(s)) for d, s in zip([view] + donors, swaps)]
    strip = save_rgb(args.out / "appearance_swap.png", labelled_strip(panels))
    results["appearance_swap"] = {
        "view": names[view], "image": str(strip),
        "renders": [{"embedding_of": names[d], "donor_photo_mean_rgb": data.image(d).reshape(-1, 3).mean(0).tolist(),
                     "render_mean_rgb": s.reshape(-1, 3).mean(0).tolist()} for d, s in zip([view] + donors, swaps)],
        "max_mean_rgb_difference_between_renders": float(np.max(np.ptp([s.reshape(-1, 3).mean(0) for s in swaps],
                                                                       axis=0))),
    }

    # (b) transients of the photo with the most person pixels (ingest masks).
    counts = count_mask_pixels(sfm_out / keys.MASKS_PREFIX, names, masks)
    person = names.index(max(names, key=lambda n: counts[n]))
    layers: ImageLayers = render_layers(model, data, person)
    original = to_u8(data.image(person).cpu().numpy())
    static = to_u8(layers.rgb_static)
    beta_min = config.model.field.beta_min  # type: ignore[union-attr]
    assert layers.transient_alpha is not None and layers.beta is not None and layers.transient_rgb is not None
    beta_hi = float(np.percentile(layers.beta, 99.5))
    panels_b = [("original", original), ("static render", static), ("full render", to_u8(layers.rgb)),
                ("transient rgb", to_u8(layers.transient_rgb)), ("transient opacity", colormap(layers.transient_alpha, 0, 1)),
                (f"beta {beta_min:g}..{beta_hi:.2f}", colormap(layers.beta, beta_min, beta_hi))]
    stem = Path(names[person]).stem
    files = {label: str(save_rgb(args.out / f"{stem}_{label.split()[0] if label.startswith('beta') else label.replace(' ', '_')}.png", img))
             for label, img in panels_b}
    files["strip"] = str(save_rgb(args.out / "transients.png", labelled_strip(panels_b)))

    # (c) people in the original vs the static render, at the render's resolution.
    ingest_mask = ~data.valid_mask(person).cpu().numpy() if args.train_masks else None
    if ingest_mask is None:
        masked = load_dataset(cameras, sfm_out / keys.FRAMES_PREFIX, box, names=[names[person]],
                              mask_dir=sfm_out / keys.MASKS_PREFIX, mask_names=masks,
                              config=DataConfig(downscale=args.downscale, use_masks=True))
        ingest_mask = ~masked.valid_mask(0).cpu().numpy()
    seg_cfg = SegmentationConfig()
    detector = PersonDetector(DetectorConfig(score_threshold=0.3, num_threads=args.threads))
    levels = (0.3, 0.5)
    with PersonSegmenter(seg_cfg) as segmenter:
        found = {label: people_in(img, detector, segmenter, seg_cfg, levels)
                 for label, img in (("original", original), ("static_render", static), ("full_render", to_u8(layers.rgb)))}
    det_mask = found["original"].pop("_mask")
    for v in found.values():
        v.pop("_mask", None)
    t_in, t_out = inside_outside_mean(layers.transient_alpha, ingest_mask)
    b_in, b_out = inside_outside_mean(layers.beta, ingest_mask)
    td_in, td_out = inside_outside_mean(layers.transient_alpha, det_mask)
    results["transients"] = {
        "frame": names[person], "ingest_mask_pixels_full_res": counts[names[person]],
        "render_size_wh": list(data.sizes[person][::-1]), "files": files,
        "people": found,
        "ingest_mask_share": float(ingest_mask.mean()),
        "transient_opacity_in_ingest_mask": t_in, "transient_opacity_outside_ingest_mask": t_out,
        "beta_in_ingest_mask": b_in, "beta_outside_ingest_mask": b_out,
        "transient_opacity_in_segmented_people": td_in, "transient_opacity_outside_segmented_people": td_out,
        "static_psnr_outside_mask": float(-10 * np.log10(np.mean(
            (layers.rgb_static[~ingest_mask] - original[~ingest_mask] / 255.0) ** 2))),
    }

    print(f"\ntrained {training['steps']} steps in {training['train_seconds']:.0f}s, train-ray PSNR "
          f"{training['final_train_psnr']:.2f} dB, {len(names)} views at {w}x{h}")
    print(f"\n(a) appearance swap of {names[view]} ({strip})")
    print(f"  {'embedding of':32s} {'render mean RGB':>24s} {'photo mean RGB':>24s}")
    for r in results["appearance_swap"]["renders"]:
        fmt = lambda c: " ".join(f"{x:.3f}" for x in c)  # noqa: E731
        print(f"  {r['embedding_of']:32s} {fmt(r['render_mean_rgb']):>24s} {fmt(r['donor_photo_mean_rgb']):>24s}")
    tr = results["transients"]
    print(f"\n(b,c) people in {names[person]} ({files['strip']})")
    print(f"  {'image':14s} {'boxes>=0.3':>10s} {'boxes>=0.5':>10s} {'person px':>10s} {'share':>7s}")
    for label, v in found.items():
        print(f"  {label:14s} {v['boxes_score_ge_0.3']:10d} {v['boxes_score_ge_0.5']:10d} {v['person_pixels']:10d}"
              f" {v['person_pixel_share']:7.3f}")
    print(f"  transient opacity inside / outside the ingest person mask: {t_in:.3f} / {t_out:.3f}")
    print(f"  transient opacity inside / outside the segmented people:   {td_in:.3f} / {td_out:.3f}")
    print(f"  beta inside / outside the ingest person mask:              {b_in:.3f} / {b_out:.3f}")
    write_result(results, args.json, "nerf_sacre_coeur")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
