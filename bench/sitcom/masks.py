"""The ingest's person maskers on a generated episode's frames against its truth labels: the share of the true person
pixels masked (over all frames, and the median frame's), the share of the mask on a person grown by the masker's
dilation, and the CPU time per frame.

    python -m bench.sitcom.masks DIR [DIR ...] [--maskers segmentation,people] [--out FILE]

DIR is a `sitcoms3d demo` output or a `sitcoms3d generate` folder (episode/ and truth/ beside each other). The
maskers run with the ingest's default settings (services/ingest/config.py), frame by frame as the ingest stage
runs them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from bench.common import write_result
from services.ingest.config import IngestConfig
from services.persons.masker import build_masker, dilate_mask
from shared.synthetic.sitcom import load_truth


def score_masker(root: Path, name: str) -> dict:
    config = IngestConfig()
    masker_conf = config.masker_config()
    masker = build_masker(name, masker_conf, config.keypoints)
    truth = load_truth(root / "truth" / "truth.json")
    seen = covered = masked = on_person = 0
    per_frame: list[float] = []
    cpu = 0.0
    try:
        for frame in truth.frames:
            labels = cv2.imread(str(root / "truth" / frame.labels), cv2.IMREAD_UNCHANGED) > 0
            rgb = cv2.cvtColor(cv2.imread(str(root / "episode" / frame.image_name)), cv2.COLOR_BGR2RGB)
            t0 = time.process_time()
            mask = masker.mask(rgb) > 0
            cpu += time.process_time() - t0
            grown = dilate_mask(labels.astype(np.uint8), masker_conf.dilation_for(rgb.shape[1], rgb.shape[0])) > 0
            seen += int(labels.sum())
            covered += int((labels & mask).sum())
            masked += int(mask.sum())
            on_person += int((mask & grown).sum())
            if labels.any():
                per_frame.append(float((labels & mask).sum() / labels.sum()))
    finally:
        getattr(masker, "close", lambda: None)()
    return {"episode": str(root), "masker": name, "frames": len(truth.frames),
            "person_pixels_masked": covered / max(seen, 1),
            "median_frame_masked": float(np.median(per_frame)) if per_frame else None,
            "mask_on_person": on_person / max(masked, 1), "cpu_s_per_frame": cpu / max(len(truth.frames), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dirs", nargs="+", type=Path)
    parser.add_argument("--maskers", default="segmentation,people")
    parser.add_argument("--out")
    args = parser.parse_args()
    rows = [score_masker(d, name) for d in args.dirs for name in args.maskers.split(",")]
    print(f"{'episode':<28} {'masker':<13} {'person px masked':>16} {'median frame':>12} {'mask on person':>14} "
          f"{'CPU s/frame':>11}")
    for r in rows:
        print(f"{Path(r['episode']).name:<28} {r['masker']:<13} {r['person_pixels_masked']:>16.1%} "
              f"{r['median_frame_masked'] or 0:>12.1%} {r['mask_on_person']:>14.1%} {r['cpu_s_per_frame']:>11.3f}")
    write_result({"rows": rows}, args.out, "sitcom_masks")


if __name__ == "__main__":
    main()
