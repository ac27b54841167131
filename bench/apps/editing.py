"""Edits on the generated sitcom episode (issue 14), scored against the generator's truth.

* Person removal: every fitted person of every frame removed in turn (the product's defaults: its SfM cameras, its
  fitted bodies, its person masks, its NeRF under the frame's appearance). PSNR inside the filled hole against the
  generator's true set-only image (its own set renderer, the shot's light recovered from the person-free pixels),
  beside OpenCV's Telea inpainting of the same hole. Goal >= 25 dB.
* Object insertion: a 0.5 m box set down behind each visible actor (partly hidden by the actor), placed in the
  truth's world and moved into the SfM world by the camera alignment. IoU of its visible pixels against the truth's
  (the same box ray cast in the true camera with the true set depth and the true actors' meshes). Goal >= 0.9.
* Second row ("true bodies"): the same with the true actors' meshes moved into the SfM world in place of the fits
  (a convenient input: isolates the NeRF and the masks from the body fits).
* Time of one edit on the frame scaled to 640x360 (camera scaled with it), NeRF and body model already loaded.

    python -m bench.apps.editing --demo out/demo --nerf-steps 3000

`--nerf-steps N` retrains the NeRF on a copy of the demo's result (the quick demo's is 300 steps at 1/8 size);
0 uses it as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import RESULTS, write_result
from evaluation.episode.editing import (frame_labels, frame_set_depth, lit_set_image, mask_iou, psnr_inside,
                                        truth_camera, truth_people)
from evaluation.episode.score import align_cameras
from services.editing.episode import FrameScene, appearance_index, frame_scene, nerf_set_renderer, read_cameras
from services.editing.insertion import insert_object
from services.editing.layers import people_depths
from services.editing.meshes import Mesh, body_meshes, posed_object, primitive_mesh
from services.editing.removal import remove_person, telea_baseline
from shared.contracts import artifacts as keys
from shared.contracts.editing import EditBase, ObjectPose, PrimitiveObject
from shared.errors import InputError
from shared.geometry.similarity import Similarity
from shared.synthetic.render import PinholeCamera

BOX_M = 0.5
COLOUR = (200, 60, 40)
RENDER_DOWNSCALE = EditBase.model_fields["render_downscale"].default  # the product's default


def to_sfm(sim: Similarity, points: np.ndarray) -> np.ndarray:
    """Inverse of `sim` (SfM -> truth): truth world points into the SfM world."""
    return (np.asarray(points) - sim.translation) @ sim.rotation / sim.scale


def retrain_nerf(demo: Path, result: Path, steps: int, downscale: float) -> float:
    from services.pipeline.embedded import run_embedded

    shutil.rmtree(result / "nerf", ignore_errors=True)
    t0 = time.perf_counter()
    run_embedded(demo / "episode", result, ["nerf"], options={
        "preset": "quick", "nerf": {"data": {"downscale": downscale}, "heldout_renders": 0, "video": False,
                                    # the quick box (2-98 % of the points) leaves the walls out: nothing to fill with
                                    "scene_box": {"percentile_low": 0.5, "percentile_high": 99.5, "margin": 0.2},
                                    "mesh": False, "trainer": {"max_steps": steps, "time_budget_s": 3000.0}}},
                 progress=False)
    return time.perf_counter() - t0


def owner(labels: np.ndarray, body: np.ndarray) -> int | None:
    """The truth person (index) covering most of a fitted body's projection, None if nobody."""
    values = labels[body & (labels > 0)]
    return int(np.bincount(values).argmax()) - 1 if len(values) else None


def box_behind(truth_person, camera: PinholeCamera) -> tuple[np.ndarray, float]:
    """A point on the floor 0.7 m behind the person (seen from the camera) and 0.3 m aside, and a yaw."""
    pelvis = np.asarray(truth_person.joints_world)[[11, 12]].mean(0)
    away = pelvis - camera.centre
    away[2] = 0.0
    away /= max(np.linalg.norm(away), 1e-9)
    side = np.cross([0.0, 0.0, 1.0], away)
    p = pelvis + 0.7 * away + 0.3 * side
    p[2] = BOX_M / 2
    return p, 30.0


def scaled(scene: FrameScene, width: int, height: int) -> FrameScene:
    """The frame resized to width x height, its camera scaled with it (for timing at a given size)."""
    sx, sy = width / scene.camera.width, height / scene.camera.height
    K = np.diag([sx, sy, 1.0]) @ scene.camera.K
    mask = None if scene.person_mask is None else cv2.resize(scene.person_mask.astype(np.uint8), (width, height),
                                                             interpolation=cv2.INTER_NEAREST) > 0
    return dataclasses.replace(scene, camera=PinholeCamera(K, scene.camera.camtoworld, width, height),
                               image=cv2.resize(scene.image, (width, height)), person_mask=mask)


def run(args) -> dict:
    from services.humans.body.anny import AnnyBody
    from services.nerf.export import appearance_of
    from services.nerf.trainer import load_checkpoint
    from shared.store.local import LocalStore, linked_copy
    from shared.synthetic.sitcom.generate import load_truth

    demo, work = Path(args.demo), Path(args.work)
    result = work / "result"
    if not result.exists():
        linked_copy(demo / "result", result)
    train_s = None
    if args.nerf_steps and not (result / "nerf_retrained").exists():
        train_s = retrain_nerf(demo, result, args.nerf_steps, args.nerf_downscale)
        (result / "nerf_retrained").write_text(f"{args.nerf_steps} steps at downscale {args.nerf_downscale}\n")
    truth = load_truth(demo / "truth" / "truth.json")
    truth_dir = demo / "truth"
    store = LocalStore(result)
    cameras = read_cameras(store)
    sim, _ = align_cameras(cameras, truth.cameras)
    loaded = load_checkpoint(result / keys.NERF_CHECKPOINT, "cpu")
    body = AnnyBody()
    box = primitive_mesh(PrimitiveObject(shape="box", size=(BOX_M, BOX_M, BOX_M)))
    removals, inserts, times = [], [], {"remove": [], "insert": []}
    registered = {f.image_name for f in cameras.registered()}
    frames = [f for f in truth.frames if f.image_name in registered and f.people][: args.frames or None]
    for tf in frames:
        scene = frame_scene(store, tf.image_name)
        app = appearance_of(loaded.model, appearance_index(loaded.image_names, cameras, tf.image_name))
        render = nerf_set_renderer(loaded.model, app)
        tcam = truth_camera(truth, tf.image_name)
        labels = frame_labels(truth_dir, tf)
        background = lit_set_image(truth, tcam, scene.image, labels == 0)
        fitted = body_meshes(body, scene.people, scene.world_scale)
        true_meshes = truth_people(truth, tf, body)
        true_in_sfm: list[Mesh] = [(to_sfm(sim, v), f) for v, f in true_meshes]
        bodies = people_depths(scene.camera, fitted)
        for i, person in enumerate(scene.people):
            k = owner(labels, np.isfinite(bodies[..., i]))
            if k is None:
                continue
            for row, meshes, target in (("product", fitted, i), ("true bodies", true_in_sfm, k)):
                res = remove_person(scene.image, scene.camera, meshes, target, render, scene.person_mask,
                                    render_downscale=args.render_downscale)
                hole = res.mask.hole
                telea = telea_baseline(scene.image, hole)
                person_px = labels == k + 1
                removals.append({
                    "frame": tf.image_name, "track": person.track_id, "actor": tf.people[k].name, "row": row,
                    "hole_px": int(hole.sum()), "person_px_covered": float(hole[labels == k + 1].mean()),
                    "psnr_db": psnr_inside(res.image, background, hole),
                    "telea_psnr_db": psnr_inside(telea, background, hole),
                    # over the true person's pixels: is the person gone (a hole beside the person scores well above)
                    "psnr_person_db": psnr_inside(res.image, background, person_px),
                    "telea_psnr_person_db": psnr_inside(telea, background, person_px)})
        tdepth = frame_set_depth(truth_dir, tf)
        for k, tp in enumerate(tf.people):
            if tp.visible_pixels < 200:
                continue
            p, yaw = box_behind(tp, tcam)
            truth_box = posed_object(box, ObjectPose(position=tuple(p), rotation_deg=(0.0, 0.0, yaw)))
            try:
                want = insert_object(scene.image, tcam, truth_box, COLOUR, true_meshes, set_depth=tdepth).visible
            except InputError:  # the box is out of this frame's view: nothing to compare
                continue
            rot = Rotation.from_matrix(sim.rotation.T @ Rotation.from_euler("z", yaw, degrees=True).as_matrix())
            pose = ObjectPose(position=tuple(to_sfm(sim, p[None])[0]), rotation_deg=tuple(rot.as_euler("xyz", True)),
                              scale=1.0 / sim.scale)
            sfm_box = posed_object(box, pose)
            for row, meshes in (("product", fitted), ("true bodies", true_in_sfm)):
                try:
                    got = insert_object(scene.image, scene.camera, sfm_box, COLOUR, meshes, render=render,
                                        render_downscale=args.render_downscale).visible
                except InputError:  # out of the estimated camera's view: nothing shown
                    got = np.zeros_like(want)
                if want.any() or got.any():
                    inserts.append({"frame": tf.image_name, "behind": tp.name, "row": row, "truth_px": int(want.sum()),
                                    "ours_px": int(got.sum()), "iou": mask_iou(want, got)})
        print(f"{tf.image_name}: {len(removals)} removals, {len(inserts)} insertions so far", flush=True)
        if len(times["insert"]) >= args.speed_frames:
            continue
        # speed: one removal and one insertion at 640x360, NeRF and body model loaded
        big = scaled(scene, *args.speed_size)
        big_fitted = body_meshes(body, big.people, big.world_scale)
        if big.people:
            t0 = time.perf_counter()
            remove_person(big.image, big.camera, big_fitted, 0, render, big.person_mask,
                          render_downscale=args.render_downscale)
            times["remove"].append(time.perf_counter() - t0)
        p, yaw = box_behind(tf.people[0], tcam)
        t0 = time.perf_counter()
        try:
            insert_object(big.image, big.camera, posed_object(box, ObjectPose(
                position=tuple(to_sfm(sim, p[None])[0]), scale=1.0 / sim.scale)), COLOUR, big_fitted, render=render,
                render_downscale=args.render_downscale)
            times["insert"].append(time.perf_counter() - t0)
        except InputError:  # out of view in this frame: nothing timed
            pass
    return {"removals": removals, "insertions": inserts, "seconds": times, "nerf_train_s": train_s,
            "nerf": {"steps": loaded.step, "retrained": (result / "nerf_retrained").read_text().strip()
                     if (result / "nerf_retrained").exists() else "no: the demo's NeRF"}, "speed_size": list(args.speed_size), "frames": len(frames),
            "render_downscale": args.render_downscale}


def summary(out: dict) -> list[dict]:
    rows = []
    for row in ("product", "true bodies"):
        rem = [r for r in out["removals"] if r["row"] == row]
        ins = [r for r in out["insertions"] if r["row"] == row]
        finite = lambda xs: [x for x in xs if np.isfinite(x)]  # noqa: E731
        rows.append({
            "row": row, "removals": len(rem),
            "psnr_median_db": float(np.median(finite([r["psnr_db"] for r in rem]))) if rem else None,
            "psnr_mean_db": float(np.mean(finite([r["psnr_db"] for r in rem]))) if rem else None,
            "telea_psnr_median_db": float(np.median(finite([r["telea_psnr_db"] for r in rem]))) if rem else None,
            "person_px_covered_mean": float(np.mean([r["person_px_covered"] for r in rem])) if rem else None,
            "psnr_person_median_db": float(np.median(finite([r["psnr_person_db"] for r in rem]))) if rem else None,
            "telea_psnr_person_median_db": float(np.median(finite([r["telea_psnr_person_db"] for r in rem])))
            if rem else None,
            "insertions": len(ins),
            "iou_mean": float(np.mean([r["iou"] for r in ins])) if ins else None,
            "iou_median": float(np.median([r["iou"] for r in ins])) if ins else None})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", required=True, help="a finished demo folder (episode/, truth/, result/)")
    ap.add_argument("--work", default=str(RESULTS / "editing_work"),
                    help="where the (hard-linked) copy of result/ goes, kept for reruns")
    ap.add_argument("--nerf-steps", type=int, default=0, help="retrain the copy's NeRF for this many steps (0: no)")
    ap.add_argument("--nerf-downscale", type=float, default=2.0)
    ap.add_argument("--frames", type=int, default=0, help="at most this many frames (0: all with people)")
    ap.add_argument("--speed-size", type=lambda t: tuple(int(v) for v in t.split("x")), default=(640, 360))
    ap.add_argument("--speed-frames", type=int, default=3, help="frames timed at --speed-size")
    ap.add_argument("--render-downscale", type=float, default=RENDER_DOWNSCALE,
                    help="NeRF fill / depth rendered at 1/k (the product's default)")
    ap.add_argument("--out", help="JSON path (default bench/results/editing.json)")
    args = ap.parse_args(argv)
    out = run(args)
    out["summary"] = summary(out)
    print(f"\n{'row':<12} {'removals':>8} {'PSNR hole':>9} {'Telea':>6} {'PSNR person':>11} {'Telea':>6} "
          f"{'covered':>8} {'inserts':>8} {'IoU mean':>8} {'IoU med':>8}   (medians, dB)")
    fmt = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    for r in out["summary"]:
        print(f"{r['row']:<12} {r['removals']:>8} {fmt(r['psnr_median_db']):>9} {fmt(r['telea_psnr_median_db']):>6} "
              f"{fmt(r['psnr_person_median_db']):>11} {fmt(r['telea_psnr_person_median_db']):>6} "
              f"{fmt(r['person_px_covered_mean']):>8} {r['insertions']:>8} {fmt(r['iou_mean'], 3):>8} "
              f"{fmt(r['iou_median'], 3):>8}")
    for kind, ts in out["seconds"].items():
        if ts:
            print(f"{kind} at {out['speed_size'][0]}x{out['speed_size'][1]}: median {np.median(ts):.2f} s, "
                  f"max {np.max(ts):.2f} s over {len(ts)} (machine shared)")
    write_result(out, args.out, "editing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
