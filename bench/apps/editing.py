"""Edits on the generated sitcom episode (issue 14), scored against the generator's truth.

* Person removal: every fitted person of every frame removed in turn (the product's defaults: its SfM cameras, its
  fitted bodies and detections, its person masks, the set from other frames where they saw it, then the NeRF, then
  inpainting where the NeRF has no surface). PSNR inside the filled hole against the generator's true set-only
  image (its own set renderer, the shot's light recovered from the person-free pixels), beside OpenCV's Telea
  inpainting of the same hole. Goal >= 25 dB. Rows: "product"; "frames+inpaint" (what no frame saw inpainted);
  "body+near mask" (the hole before: the fitted body and the segmentation near it); "nerf only" (no other frames,
  with the split of its error: colour, cameras, detail, depth); "true bodies" (the hole from the true actors'
  meshes moved into the SfM world: a convenient input).
* Object insertion: a 0.5 m box set down behind each visible actor (partly hidden by the actor), placed in the
  truth's world and moved into the SfM world by the camera alignment. IoU of its visible pixels against the truth's
  (the same box ray cast in the true camera with the true set depth and the true actors' meshes). Goal >= 0.9.
  Rows: "product" (the fitted bodies' own silhouettes hide it, people_occlusion "meshes"); "person mask" (people
  hide it inside the frame's segmented person mask, at their fitted bodies' depth); "true bodies" (the true actors' meshes in the SfM
  world, the NeRF's depth); "fitted people, true set" (the product's people on the true set's depth seen from the
  SfM camera); "true bodies, true set" (what is left is the cameras' error); "projection only" (no occluders on
  either side: the box's own projection).
* Time of one edit on the frame scaled to 640x360 (camera scaled with it), NeRF and body model already loaded.

    python -m bench.apps.editing --demo out/demo --nerf-steps 3000

`--nerf-steps N` retrains the NeRF on a copy of the demo's result (the quick demo's is 300 steps at 1/8 size);
0 uses it as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import RESULTS, write_result
from evaluation.episode.editing import (
    blurred_to,
    depth_split,
    frame_labels,
    frame_set_depth,
    lit_set_image,
    low_frequency_share,
    mask_iou,
    psnr_inside,
    seen_elsewhere,
    sfm_truth_renderer,
    truth_camera,
    truth_people,
)
from evaluation.episode.score import align_cameras
from services.editing.episode import (
    FrameScene,
    appearance_index,
    frame_scene,
    nerf_set_renderer,
    person_outlines,
    read_cameras,
    segmented_people,
    set_points,
    source_views,
)
from services.editing.insertion import insert_object
from services.editing.layers import mask_window, people_depths, render_window
from services.editing.meshes import Mesh, body_meshes, posed_object, primitive_mesh
from services.editing.removal import PersonOutline, remove_person, telea_baseline
from shared.contracts import artifacts as keys
from shared.contracts.editing import EditBase, ObjectPose, PrimitiveObject, RemovalFill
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


def ROWS(fitted: list[Mesh], i: int, true_in_sfm: list[Mesh], k: int, outlines: list[PersonOutline],
         base: RemovalFill):
    """The removal rows: the product (its defaults: the person's segmented pixels by its detection, other frames,
    then the NeRF, then inpainting where the NeRF has no surface), the same inpainting what no frame saw, the hole
    before (the fitted body and the segmentation near it), the NeRF alone (the fill before other frames were
    used), and the true bodies (a convenient input: the hole from the true actors' meshes, no detections)."""
    return (("product", fitted, i, base, outlines),
            ("frames+inpaint", fitted, i, base.model_copy(update={"unseen": "inpaint"}), outlines),
            ("body+near mask", fitted, i, base, None),
            ("nerf only", fitted, i, base.model_copy(update={"source_frames": 0}), outlines),
            ("true bodies", true_in_sfm, k, base, None))


def removal_diagnosis(scene: FrameScene, meshes: list[Mesh], target: int, render, oracle, background: np.ndarray,
                      hole: np.ndarray, args, nerf_downscale: float, outlines: list[PersonOutline] | None) -> dict:
    """Where the NeRF fill's error comes from, inside the hole: colour (the NeRF's colour given the perfect
    colour gain per channel), the cameras (the true set rendered in the SfM camera: what a perfect NeRF would
    give), detail (the truth brought down to the NeRF's resolution and back), and the NeRF's depth against the
    true set's depth in the SfM camera (fog and floaters nearer, holes farther or missing)."""
    window = mask_window(hole, 2)
    x0, y0, x1, y1 = window
    view = render_window(render, scene.camera, window, args.render_downscale)
    truth_view = render_window(oracle, scene.camera, window)
    h = hole[y0:y1, x0:x1]
    nerf, want = view.rgb[h].astype(float), background[y0:y1, x0:x1][h].astype(float)
    gain = (nerf * want).sum(0) / np.maximum((nerf * nerf).sum(0), 1e-9)
    as_image = lambda rgb: np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    crop = background[y0:y1, x0:x1]
    perfect = remove_person(scene.image, scene.camera, meshes, target, oracle, scene.person_mask, fill=RemovalFill(
        source_frames=0, colour_match=False), outlines=outlines,
        mask_grown_px=scene.mask_dilation_px)
    return {"nerf_raw_psnr_db": psnr_inside(view.rgb, crop, h),
            "nerf_best_gain_psnr_db": psnr_inside(as_image(view.rgb * gain), crop, h),
            "perfect_nerf_psnr_db": psnr_inside(perfect.image, background, hole),
            "truth_in_sfm_camera_psnr_db": psnr_inside(truth_view.rgb, crop, h),
            "detail_ceiling_psnr_db": psnr_inside(blurred_to(background, nerf_downscale * args.render_downscale),
                                                  background, hole),
            "depth": depth_split(view.depth, truth_view.depth, h)}


def scaled(scene: FrameScene, width: int, height: int) -> FrameScene:
    """The frame resized to width x height, its camera scaled with it (for timing at a given size)."""
    sx, sy = width / scene.camera.width, height / scene.camera.height
    K = np.diag([sx, sy, 1.0]) @ scene.camera.K
    mask = None if scene.person_mask is None else cv2.resize(scene.person_mask.astype(np.uint8), (width, height),
                                                             interpolation=cv2.INTER_NEAREST) > 0
    people = [p.model_copy(update={
        "box": p.box.model_copy(update={"x0": p.box.x0 * sx, "y0": p.box.y0 * sy, "x1": p.box.x1 * sx,
                                        "y1": p.box.y1 * sy}),
        "keypoints": [[x * sx, y * sy, c] for x, y, c in p.keypoints]}) for p in scene.people]
    return dataclasses.replace(scene, camera=PinholeCamera(K, scene.camera.camtoworld, width, height),
                               image=cv2.resize(scene.image, (width, height)), person_mask=mask, people=people,
                               mask_dilation_px=round(scene.mask_dilation_px * float(np.hypot(sx, sy)) / np.sqrt(2)))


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
    nerf_downscale = args.nerf_downscale if (result / "nerf_retrained").exists() else args.nerf_data_downscale
    truth = load_truth(demo / "truth" / "truth.json")
    truth_dir = demo / "truth"
    store = LocalStore(result)
    cameras = read_cameras(store)
    sim, _ = align_cameras(cameras, truth.cameras)
    loaded = load_checkpoint(result / keys.NERF_CHECKPOINT, "cpu")
    body = AnnyBody()
    box = primitive_mesh(PrimitiveObject(shape="box", size=(BOX_M, BOX_M, BOX_M)))
    points = set_points(store)  # the hole's depth where the NeRF has none (RemovalFill.depth_planes)
    removals, inserts, times = [], [], {"remove": [], "insert": []}
    truth_maps: dict = {}  # the truth frames' set depth and labels, read once (seen_elsewhere)
    cpu = {"remove": [], "insert": []}  # process CPU seconds (all threads): less sensitive to a shared machine
    registered = {f.image_name for f in cameras.registered()}
    frames = [f for f in truth.frames if f.image_name in registered and f.people][:: args.stride][: args.frames or None]
    for tf in frames:
        scene = frame_scene(store, tf.image_name)
        app = appearance_of(loaded.model, appearance_index(loaded.image_names, cameras, tf.image_name))
        render = nerf_set_renderer(loaded.model, app)
        tcam = truth_camera(truth, tf.image_name)
        labels = frame_labels(truth_dir, tf)
        background, gains = lit_set_image(truth, tcam, scene.image, labels == 0)
        oracle = sfm_truth_renderer(truth, sim, gains)  # a perfect NeRF in the SfM cameras
        fitted = body_meshes(body, scene.people, scene.world_scale)
        true_meshes = truth_people(truth, tf, body)
        true_in_sfm: list[Mesh] = [(to_sfm(sim, v), f) for v, f in true_meshes]
        bodies = people_depths(scene.camera, fitted)
        outlines = person_outlines(scene.people)
        for i, person in enumerate(scene.people if "removal" in args.parts else []):
            k = owner(labels, np.isfinite(bodies[..., i]))
            if k is None:
                continue
            person_px = labels == k + 1
            for row, meshes, target, fill, outl in ROWS(fitted, i, true_in_sfm, k, outlines, args.fill):
                if args.removal_rows and row not in args.removal_rows:
                    continue
                sources = source_views(scene, meshes[target][0].mean(0), fill)
                res = remove_person(scene.image, scene.camera, meshes, target, render, scene.person_mask,
                                    render_downscale=args.render_downscale, sources=sources, fill=fill,
                                    outlines=outl, mask_grown_px=scene.mask_dilation_px, set_points=points)
                hole = res.mask.hole
                telea = telea_baseline(scene.image, hole)
                rec = {
                    "frame": tf.image_name, "track": person.track_id, "actor": tf.people[k].name, "row": row,
                    "hole_px": int(hole.sum()), "person_px_covered": float(hole[person_px].mean()),
                    "person_px_left": int((person_px & ~hole).sum()),
                    # set pixels filled beside the person (per person pixel), other people's pixels filled
                    "set_px_filled_per_person_px": float((hole & (labels == 0)).sum() / max(person_px.sum(), 1)),
                    "other_people_px_filled": int((hole & (labels > 0) & ~person_px).sum()),
                    "psnr_db": psnr_inside(res.image, background, hole),
                    "telea_psnr_db": psnr_inside(telea, background, hole),
                    # over the true person's pixels: is the person gone (a hole beside the person scores well above)
                    "psnr_person_db": psnr_inside(res.image, background, person_px),
                    "telea_psnr_person_db": psnr_inside(telea, background, person_px),
                    "sources_used": res.sources_used,
                    "from_frames_share": float(res.from_frames[hole].mean()) if hole.any() else 0.0,
                    "psnr_from_frames_db": psnr_inside(res.image, background, hole & res.from_frames),
                    "psnr_from_nerf_db": psnr_inside(res.image, background, hole & ~res.from_frames & ~res.inpainted),
                    "inpainted_share": float(res.inpainted[hole].mean()) if hole.any() else 0.0,
                    "psnr_inpainted_db": psnr_inside(res.image, background, hole & res.inpainted),
                    "low_frequency_share": low_frequency_share(res.image, background, hole)}
                if row == "product":  # what any fill from the footage could take from other frames at best
                    rec.update(seen_elsewhere(truth, truth_dir, tf, hole, maps=truth_maps))
                if row == "nerf only":  # where the NeRF-only fill loses: the split of its error
                    rec.update(removal_diagnosis(scene, meshes, target, render, oracle, background, hole, args,
                                                 nerf_downscale, outl))
                removals.append(rec)
        tdepth = frame_set_depth(truth_dir, tf)
        segmented = segmented_people(scene)
        for k, tp in enumerate(tf.people if "insertion" in args.parts else []):
            if tp.visible_pixels < 200:
                continue
            p, yaw = box_behind(tp, tcam)
            truth_box = posed_object(box, ObjectPose(position=tuple(p), rotation_deg=(0.0, 0.0, yaw)))
            try:
                want = insert_object(scene.image, tcam, truth_box, COLOUR, true_meshes, set_depth=tdepth).visible
                bare = insert_object(scene.image, tcam, truth_box, COLOUR, []).visible  # no occluders at all
            except InputError:  # the box is out of this frame's view: nothing to compare
                continue
            rot = Rotation.from_matrix(sim.rotation.T @ Rotation.from_euler("z", yaw, degrees=True).as_matrix())
            pose = ObjectPose(position=tuple(to_sfm(sim, p[None])[0]), rotation_deg=tuple(rot.as_euler("xyz", True)),
                              scale=1.0 / sim.scale)
            sfm_box = posed_object(box, pose)
            # the split of what loses IoU: "projection only" (no occluders either side: the cameras and the pose
            # moved between worlds), "true bodies, true set" (the true set's depth and actors in the SfM camera: the
            # cameras), "true bodies" (the NeRF's depth for the set), "fitted people, true set" (the product's
            # people alone)
            for row, meshes, set_render, mask, truth_px in (
                    ("product", fitted, render, None, want), ("person mask", fitted, render, segmented, want),
                    ("true bodies", true_in_sfm, render, None, want),
                    ("fitted people, true set", fitted, oracle, None, want),
                    ("true bodies, true set", true_in_sfm, oracle, None, want),
                    ("projection only", [], None, None, bare)):
                try:
                    got = insert_object(scene.image, scene.camera, sfm_box, COLOUR, meshes, render=set_render,
                                        render_downscale=args.render_downscale if set_render is render else 1.0,
                                        person_mask=mask,
                                        set_margin=args.set_margin if set_render is render else 0.0).visible
                except InputError:  # out of the estimated camera's view: nothing shown
                    got = np.zeros_like(truth_px)
                if truth_px.any() or got.any():
                    inserts.append({"frame": tf.image_name, "behind": tp.name, "row": row,
                                    "truth_px": int(truth_px.sum()), "ours_px": int(got.sum()),
                                    "iou": mask_iou(truth_px, got),
                                    # pixels shown where the truth hides the box, hidden where it shows
                                    "false_shown_px": int((got & ~truth_px).sum()),
                                    "false_hidden_px": int((truth_px & ~got).sum())})
        print(f"{tf.image_name}: {len(removals)} removals, {len(inserts)} insertions so far", flush=True)
        if len(times["insert"]) >= args.speed_frames or "speed" not in args.parts:
            continue
        # speed: one removal and one insertion at 640x360, NeRF and body model loaded
        big = scaled(scene, *args.speed_size)
        big_fitted = body_meshes(body, big.people, big.world_scale)
        if big.people:  # as apply_edit does it: the other frames chosen and read, then the removal
            t0, c0 = time.perf_counter(), time.process_time()
            fill = args.fill
            remove_person(big.image, big.camera, big_fitted, 0, render, big.person_mask,
                          render_downscale=args.render_downscale,
                          sources=source_views(big, big_fitted[0][0].mean(0), fill), fill=fill,
                          outlines=person_outlines(big.people), mask_grown_px=big.mask_dilation_px,
                          set_points=set_points(store))
            times["remove"].append(time.perf_counter() - t0)
            cpu["remove"].append(time.process_time() - c0)
        p, yaw = box_behind(tf.people[0], tcam)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            insert_object(big.image, big.camera, posed_object(box, ObjectPose(
                position=tuple(to_sfm(sim, p[None])[0]), scale=1.0 / sim.scale)), COLOUR, big_fitted, render=render,
                render_downscale=args.render_downscale)
            times["insert"].append(time.perf_counter() - t0)
            cpu["insert"].append(time.process_time() - c0)
        except InputError:  # out of view in this frame: nothing timed
            pass
    return {"removals": removals, "insertions": inserts, "seconds": times, "cpu_seconds": cpu,
            "loadavg_end": list(os.getloadavg()), "nerf_train_s": train_s,
            "nerf": {"steps": loaded.step, "retrained": (result / "nerf_retrained").read_text().strip()
                     if (result / "nerf_retrained").exists() else "no: the demo's NeRF"}, "speed_size": list(args.speed_size),
            "frames": len(frames), "stride": args.stride, "fill": args.fill.model_dump(),
            "render_downscale": args.render_downscale}


def _median(rows: list[dict], key: str, sub: str | None = None) -> float | None:
    values = [r[key] if sub is None else r[key][sub] for r in rows if key in r]
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


REMOVAL_ROWS = ("product", "frames+inpaint", "body+near mask", "nerf only", "true bodies")
INSERTION_ROWS = ("product", "person mask", "true bodies", "fitted people, true set", "true bodies, true set",
                  "projection only")
DIAGNOSIS = (("nerf_raw_psnr_db", None), ("nerf_best_gain_psnr_db", None), ("perfect_nerf_psnr_db", None),
             ("detail_ceiling_psnr_db", None), ("low_frequency_share", None), ("depth", "nearer"),
             ("depth", "farther"), ("depth", "missing"), ("depth", "median_rel"))


def summary(out: dict) -> dict:
    removal, insertion = [], []
    for row in REMOVAL_ROWS:
        rem = [r for r in out["removals"] if r["row"] == row]
        removal.append({"row": row, "removals": len(rem), **{
            f"{k}_median": _median(rem, k) for k in (
                "psnr_db", "telea_psnr_db", "psnr_person_db", "telea_psnr_person_db", "person_px_covered",
                "person_px_left", "set_px_filled_per_person_px", "other_people_px_filled", "from_frames_share", "psnr_from_frames_db", "psnr_from_nerf_db",
                "inpainted_share", "psnr_inpainted_db",
                "low_frequency_share", "sources_used", "seen_share", "seen_same_shot_share")},
            "psnr_mean_db": float(np.mean([r["psnr_db"] for r in rem if np.isfinite(r["psnr_db"])])) if rem else None})
    diag = [r for r in out["removals"] if "nerf_raw_psnr_db" in r]
    diagnosis = {(k if sub is None else f"{k}_{sub}"): _median(diag, k, sub) for k, sub in DIAGNOSIS}
    for row in INSERTION_ROWS:
        ins = [r for r in out["insertions"] if r["row"] == row]
        insertion.append({"row": row, "insertions": len(ins),
                          "iou_mean": float(np.mean([r["iou"] for r in ins])) if ins else None,
                          "iou_median": float(np.median([r["iou"] for r in ins])) if ins else None,
                          # over every insertion: wrong pixels per true visible pixel
                          **{f"{k}_per_truth_px": float(sum(r[k] for r in ins) / max(sum(r["truth_px"] for r in ins),
                                                                                       1)) if ins else None
                             for k in ("false_shown_px", "false_hidden_px")}})
    return {"removal": removal, "removal_diagnosis": diagnosis, "insertion": insertion}


def print_summary(out: dict) -> None:
    fmt = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"
    sm = out["summary"]
    print(f"\nremoval (medians; PSNR in dB inside the hole unless said)\n{'row':<15} {'n':>4} {'PSNR hole':>9} "
          f"{'Telea':>6} {'PSNR person':>11} {'Telea':>6} {'covered':>8} {'set/px':>6} {'frames %':>8} {'PSNR frames':>11} "
          f"{'PSNR nerf':>9} {'inpaint %':>9} {'PSNR inp.':>9} {'low-freq':>8} {'sources':>7}")
    for r in sm["removal"]:
        print(f"{r['row']:<15} {r['removals']:>4} {fmt(r['psnr_db_median']):>9} {fmt(r['telea_psnr_db_median']):>6} "
              f"{fmt(r['psnr_person_db_median']):>11} {fmt(r['telea_psnr_person_db_median']):>6} "
              f"{fmt(r['person_px_covered_median']):>8} {fmt(r['set_px_filled_per_person_px_median']):>6} "
              f"{fmt(None if r['from_frames_share_median'] is None else 100 * r['from_frames_share_median'], 0):>8} "
              f"{fmt(r['psnr_from_frames_db_median']):>11} {fmt(r['psnr_from_nerf_db_median']):>9} "
              f"{fmt(None if r['inpainted_share_median'] is None else 100 * r['inpainted_share_median'], 0):>9} "
              f"{fmt(r['psnr_inpainted_db_median']):>9} "
              f"{fmt(r['low_frequency_share_median']):>8} {fmt(r['sources_used_median'], 0):>7}")
    p = sm["removal"][0]
    if p["seen_share_median"] is not None:
        print(f"\nthe product's hole pixels another frame saw directly (truth; the ceiling of 'frames %'): "
              f"{fmt(100 * p['seen_share_median'], 0)} % (same shot {fmt(100 * p['seen_same_shot_share_median'], 0)} %)")
    d = sm["removal_diagnosis"]
    print("\nthe NeRF-only fill's error, inside the hole (medians):")
    print(f"  NeRF render {fmt(d['nerf_raw_psnr_db'])} dB; with the best per-channel gain {fmt(d['nerf_best_gain_psnr_db'])}"
          f" dB (colour); share of the error that is smooth (sigma 8 px) {fmt(d['low_frequency_share'])}")
    print(f"  a perfect NeRF in the SfM cameras {fmt(d['perfect_nerf_psnr_db'])} dB (cameras + mask); the truth at the "
          f"NeRF's resolution {fmt(d['detail_ceiling_psnr_db'])} dB (detail ceiling)")
    print(f"  NeRF depth vs the true set's: nearer by >10 % {fmt(d['depth_nearer'])} (fog / floaters), farther "
          f"{fmt(d['depth_farther'])}, none {fmt(d['depth_missing'])}, median |rel. error| {fmt(d['depth_median_rel'], 3)}")
    print(f"\ninsertion\n{'row':<24} {'n':>4} {'IoU mean':>8} {'IoU med':>8} {'shown/px':>8} {'hidden/px':>9}")
    for r in sm["insertion"]:
        print(f"{r['row']:<24} {r['insertions']:>4} {fmt(r['iou_mean'], 3):>8} {fmt(r['iou_median'], 3):>8} "
              f"{fmt(r['false_shown_px_per_truth_px'], 3):>8} {fmt(r['false_hidden_px_per_truth_px'], 3):>9}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", required=True, help="a finished demo folder (episode/, truth/, result/)")
    ap.add_argument("--work", default=str(RESULTS / "editing_work"),
                    help="where the (hard-linked) copy of result/ goes, kept for reruns")
    ap.add_argument("--nerf-steps", type=int, default=0, help="retrain the copy's NeRF for this many steps (0: no)")
    ap.add_argument("--nerf-downscale", type=float, default=2.0)
    ap.add_argument("--nerf-data-downscale", type=float, default=8.0,
                    help="the demo NeRF's training downscale (the quick preset's 8), for the detail ceiling")
    ap.add_argument("--frames", type=int, default=0, help="at most this many frames (0: all with people)")
    ap.add_argument("--stride", type=int, default=1,
                    help="every k-th of those frames (before --frames): a few frames spread over the shots")
    ap.add_argument("--parts", type=lambda t: set(t.split(",")), default={"removal", "insertion", "speed"},
                    help="what to measure, comma-separated: removal, insertion, speed")
    ap.add_argument("--removal-rows", type=lambda t: set(t.split(",")), default=set(),
                    help="only these removal rows, comma-separated (default: all)")
    ap.add_argument("--set-margin", type=float, default=0.0,
                    help="insertion: the NeRF's set depth taken this fraction farther (fog pulls it nearer)")
    ap.add_argument("--speed-size", type=lambda t: tuple(int(v) for v in t.split("x")), default=(640, 360))
    ap.add_argument("--speed-frames", type=int, default=3, help="frames timed at --speed-size")
    ap.add_argument("--render-downscale", type=float, default=RENDER_DOWNSCALE,
                    help="NeRF fill / depth rendered at 1/k (the product's default)")
    ap.add_argument("--fill", type=RemovalFill.model_validate_json, default=RemovalFill(),
                    help='the removal fill\'s options as JSON, e.g. \'{"checked_frames": 6}\' (default: the product\'s)')
    ap.add_argument("--out", help="JSON path (default bench/results/editing.json)")
    args = ap.parse_args(argv)
    out = run(args)
    out["summary"] = summary(out)
    print_summary(out)
    for kind, ts in out["seconds"].items():
        if ts:
            print(f"{kind} at {out['speed_size'][0]}x{out['speed_size'][1]}: median {np.median(ts):.2f} s, "
                  f"max {np.max(ts):.2f} s over {len(ts)}; CPU median {np.median(out['cpu_seconds'][kind]):.2f} s, "
                  f"max {np.max(out['cpu_seconds'][kind]):.2f} s "
                  f"(load average at the end {out['loadavg_end'][0]:.1f})")
    write_result(out, args.out, "editing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
