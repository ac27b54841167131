"""SfM benchmark: our stage against plain pycolmap defaults on real photos (fox), and on the synthetic episode.

    python -m bench.sfm.benchmark --out bench/results/sfm.json [--scale 0.5] [--skip-plain]
        [--camera-models SIMPLE_PINHOLE,SIMPLE_RADIAL] [--skip-synthetic]

Each variant runs in its own child process so its wall time and peak memory are measured apart (wait4).
Accuracy: after a similarity alignment of camera centres to the reference (fox: transforms.json, OpenGL axes
converted to OpenCV; synthetic: its ground truth): median rotation error, median centre error as a percentage of
the largest distance between reference centres, median focal error; with SIMPLE_RADIAL, the median k1 (fox's
reference: k1 0.0578, k2 -0.0805, p1 -0.00098, p2 0.00016 in transforms.json).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import write_result
from shared.stage_contract import PRESET_NAMES

REPO = Path(__file__).resolve().parents[2]
FOX = REPO.parent / "shared" / "data" / "fox" / "data" / "nerf" / "fox"
FOX_FOCAL = 1375.5
DEFAULT_CAMERA_MODEL = "SIMPLE_PINHOLE"


def prepare_fox(dest: Path, scale: float) -> Path:
    import cv2

    (dest / "images").mkdir(parents=True, exist_ok=True)
    for src in sorted((FOX / "images").glob("*.jpg")):
        img = cv2.imread(str(src))
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(dest / "images" / src.name), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return dest


def fox_reference(scale: float):
    from shared.contracts.cameras import CameraFrame, CamerasFile
    from shared.geometry.conventions import opengl_to_opencv_c2w

    meta = json.loads((FOX / "transforms.json").read_text())
    frames = []
    for f in meta["frames"]:
        name = "images/" + Path(f["file_path"]).name
        if not (FOX / name).exists():
            continue
        k = [[FOX_FOCAL * scale, 0, meta["cx"] * scale], [0, FOX_FOCAL * scale, meta["cy"] * scale], [0, 0, 1]]
        frames.append(CameraFrame(image_name=name, width=round(meta["w"] * scale), height=round(meta["h"] * scale),
                                  intrinsics=k, camtoworld=opengl_to_opencv_c2w(np.array(f["transform_matrix"])).tolist(),
                                  registered=True))
    return CamerasFile(frames=frames)


# ---- variants, each run in a child process -------------------------------------------------------------------
def variant_ours(episode: Path, out: Path, options: str) -> None:
    from services.pipeline.embedded import run_embedded

    run_embedded(episode, out, ["sfm"], options=json.loads(options), progress=False)


def variant_plain(episode: Path, out: Path, options: str) -> None:
    """pycolmap defaults: one shared camera, default SIFT, exhaustive matching, incremental mapping, no masks."""
    import cv2  # noqa: F401
    import pycolmap

    from services.sfm.colmap import image_results
    from services.sfm.export import cameras_from_images
    from shared.contracts.frames import FrameIndex, FrameRecord

    out.mkdir(parents=True, exist_ok=True)
    db = out / "database.db"
    images = episode
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE)
    pycolmap.match_exhaustive(db)
    recs = pycolmap.incremental_mapping(db, images, out / "sparse")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    names = sorted(p.relative_to(images).as_posix() for p in images.rglob("*.jpg"))
    results = image_results(rec, names)
    shapes = {}
    for n in names:
        h, w = cv2.imread(str(images / n)).shape[:2]
        shapes[n] = (w, h)
    index = FrameIndex(frames=[FrameRecord(image_name=n, source=n, width=shapes[n][0], height=shapes[n][1])
                               for n in names])
    (out / "cameras.json").write_text(cameras_from_images(results, index).to_json())


VARIANTS = {"ours": variant_ours, "plain": variant_plain}


def run_child(variant: str, episode: Path, out: Path, options: dict) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "bench.sfm.benchmark", "--child", variant, str(episode), str(out),
                             json.dumps(options)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace")
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"variant {variant} failed:\n{err[-3000:]}")
    return {"wall_s": wall, "peak_rss_mb": usage.ru_maxrss / 1024.0}


def score(out: Path, reference) -> dict:
    from shared.contracts.cameras import CamerasFile
    from shared.geometry.camera_metrics import compare_camera_files

    est = CamerasFile.model_validate_json((out / "cameras.json").read_text())
    errors, _ = compare_camera_files(est, reference)
    k1 = [f.distortion.k1 for f in est.registered() if f.distortion is not None]
    return {"median_k1": float(np.median(k1)) if k1 else None,"registered": len(est.registered()), "frames": len(est.frames),
            "median_rotation_deg": errors.median_rotation_deg,
            "median_center_pct_of_spread": errors.median_center_error_pct_of_spread,
            "median_focal_error_pct": errors.median_focal_error_pct, "max_rotation_deg": errors.max_rotation_deg}


def print_table(rows: list[dict]) -> None:
    cols = ["dataset", "variant", "registered", "median_rotation_deg", "median_center_pct_of_spread",
            "median_focal_error_pct", "median_k1", "wall_s", "peak_rss_mb"]
    head = ["data", "variant", "reg", "rot° (med)", "centre % (med)", "focal % (med)", "k1 (med)", "wall s",
            "peak MB"]
    print(" | ".join(f"{h:>14}" for h in head))
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, "")
            if c == "registered":
                v = f"{r['registered']}/{r['frames']}"
            cells.append(f"{v:>14.3f}" if isinstance(v, float) else f"{v!s:>14}")
        print(" | ".join(cells))


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        VARIANTS[sys.argv[2]](Path(sys.argv[3]), Path(sys.argv[4]), sys.argv[5])
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, help="default bench/results/sfm.json")
    ap.add_argument("--scale", type=float, default=0.5, help="fox image scale (0.5: 540x960)")
    ap.add_argument("--skip-plain", action="store_true")
    ap.add_argument("--skip-fox", action="store_true")
    ap.add_argument("--seed", type=int, default=0, help="synthetic episode seed")
    ap.add_argument("--preset", default="default", choices=list(PRESET_NAMES), help="our stages' preset")
    ap.add_argument("--camera-models", default=DEFAULT_CAMERA_MODEL,
                    help="comma-separated sfm.camera_model values to run ours with (SIMPLE_PINHOLE, SIMPLE_RADIAL)")
    ap.add_argument("--skip-synthetic", action="store_true")
    args = ap.parse_args()
    models = [m.strip() for m in args.camera_models.split(",") if m.strip()]
    rows = []
    with tempfile.TemporaryDirectory(prefix="sitcoms3d-bench-") as tmp:
        tmp = Path(tmp)
        if not args.skip_fox:
            if not FOX.exists():
                print(f"skipping fox: {FOX} is not present")
            else:
                episode = prepare_fox(tmp / "fox", args.scale)
                reference = fox_reference(args.scale)
                variants = [("ours", m) for m in models] + ([] if args.skip_plain else [("plain", None)])
                for v, model in variants:
                    name = v if model in (None, DEFAULT_CAMERA_MODEL) else f"{v}-{model}"
                    out = tmp / f"fox_{name}"
                    options = {"preset": args.preset, **({"sfm": {"camera_model": model}} if model else {})}
                    # fox has no people: the masker still runs (as in production) but finds nothing to mask
                    stats = run_child(v, episode, out, options)
                    rows.append({"dataset": f"fox@{args.scale:g}", "variant": name, "camera_model": model, **stats,
                                 **score(out, reference)})
        if not args.skip_synthetic:
            from shared.synthetic import SyntheticEpisodeConfig, generate_episode

            synth = generate_episode(tmp / "synthetic", SyntheticEpisodeConfig(seed=args.seed))
            for v, options in (("ours", {"preset": args.preset}),
                               ("ours-unmasked", {"preset": args.preset, "sfm": {"use_masks": False}})):
                out = tmp / f"synthetic_{v}"
                stats = run_child("ours", synth.root, out, options)
                rows.append({"dataset": "synthetic", "variant": v, **stats, **score(out, synth.cameras)})
    print_table(rows)
    result = {"rows": rows, "scale": args.scale, "preset": args.preset, "camera_models": models,
              "cpu_count": os.cpu_count(),
              "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    fox_rows = {r["variant"]: r for r in rows if r["dataset"].startswith("fox")}
    if "ours" in fox_rows and "plain" in fox_rows:
        result["fox_wall_ratio_ours_over_plain"] = fox_rows["ours"]["wall_s"] / fox_rows["plain"]["wall_s"]
        print(f"\nfox wall time ours/plain: {result['fox_wall_ratio_ours_over_plain']:.2f}x (goal <= 1.2x)")
    write_result(result, args.out, "sfm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
