"""The paper-shaped ablations on a finished demo run: the humans stage rerun with configuration overrides on the
same sfm / nerf output, each variant scored against the episode's truth.

Every variant runs on a copy of the demo's store (files hard-linked: the store writes by rename, so the original
is never touched) with the 2D keypoints the demo's run detected, handed to the stage as OpenPose files
(`keypoints.source = "openpose"`): every row sees the same 2D, and the detector runs once. The rows differ only
in the humans stage's options (services/humans/config.py, services/humans/fit/config.py), so the stage can change
under them.

Tables (issue 12):
* calibrated multi-shot, scored on the multi-shot fits at the shot changes: uncalibrated (a fixed 5000 px
  focal, as the multi-shot baseline), calibrated (ours), and ours without E_glob, without the height / shape
  prior, without the structure term (the row removes E_structure from the calibrated pair fits,
  `multishot.use_structure`, and from the monocular fits, `monocular.use_structure`);
* contextual monocular, scored on the monocular fits: no context, + camera, + body scale (the shape from the
  shot changes), + structure (the product's default), all (+ ground contact on the support surfaces);
* re-ID at the shot changes: ours against the appearance and 2D-position baselines (evaluation/reid)."""

from __future__ import annotations

import json
import shutil
import time
import traceback
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field

from evaluation.episode.cross_shot import (
    CrossShotScore,
    fits_in_world,
    score_cross_shot,
)
from evaluation.episode.reid_baselines import score_reid_baselines
from evaluation.episode.score import (
    PeopleScore,
    ReidScore,
    score_cameras,
    score_people,
    score_reid,
)
from services.humans.config import HUMANS_PRESETS, HumansStageConfig
from services.humans.exports import openpose_body25
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile, ReidFile
from shared.contracts.jobs import Stage
from shared.contracts.keypoints import KeypointsFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.stage_contract import StrictModel, deep_merge
from shared.store.local import LocalStore, linked_copy

UNCALIBRATED_FOCAL_PX = 5000.0
Table = Literal["multishot", "monocular"]
_MONO_OFF = {"use_camera": False, "use_shape": False, "use_structure": False, "use_support": False}


class HumansVariant(StrictModel):
    name: str
    humans: dict[str, Any] = Field(default_factory=dict)  # overrides of the humans stage's section
    rows: dict[Table, str]  # the row label of this run in each table it belongs to
    camera_frame_methods: tuple[str, ...] = ()  # fits made without the calibrated camera: in their camera frame


def humans_variants(width: int, height: int) -> list[HumansVariant]:
    """Every run the tables need (a run shared by two tables runs once); `width`/`height` of the frames."""
    return [
        HumansVariant(name="ours", rows={"multishot": "calibrated (ours)",
                                         "monocular": "+ structure (the product's default)"}),
        HumansVariant(name="uncalibrated", rows={"multishot": f"uncalibrated ({UNCALIBRATED_FOCAL_PX:.0f} px focal)"},
                      humans={"multishot": {"mode": "uncalibrated",
                                            "focal_factor": UNCALIBRATED_FOCAL_PX / max(width, height)}},
                      camera_frame_methods=("multishot",)),
        HumansVariant(name="no_glob", rows={"multishot": "ours without E_glob"},
                      humans={"multishot": {"glob_cost_weight": 0.0, "fit": {"weights": {"glob": 0.0}}}}),
        HumansVariant(name="no_shape_prior", rows={"multishot": "ours without the height / shape prior"},
                      humans={"multishot": {"fit": {"weights": {"height": 0.0, "shape_l2": 0.0}}}}),
        HumansVariant(name="no_structure", rows={"multishot": "ours without the structure term",
                                                 "monocular": "+ body scale"},
                      humans={"multishot": {"use_structure": False},
                              "monocular": {"use_structure": False, "use_support": False}}),
        HumansVariant(name="no_context", rows={"monocular": "no context"}, humans={"monocular": _MONO_OFF},
                      camera_frame_methods=("monocular",)),
        HumansVariant(name="camera_only", rows={"monocular": "+ camera"},
                      humans={"monocular": {**_MONO_OFF, "use_camera": True}}),
        HumansVariant(name="all_terms", rows={"monocular": "all (+ ground contact)"},
                      humans={"monocular": {"use_support": True}}),
    ]


class VariantResult(BaseModel):
    name: str
    rows: dict[str, str]
    options: dict[str, Any]
    seconds: float
    failed: str | None = None
    multishot: PeopleScore | None = None
    monocular: CrossShotScore | None = None
    reid: ReidScore | None = None


class AblationReport(BaseModel):
    variants: list[VariantResult]
    reid_baselines: dict[str, ReidScore] = {}
    keypoints_detected: int  # detections handed to every variant


def write_openpose(keypoints: KeypointsFile, folder: Path) -> int:
    """One BODY_25 OpenPose file per frame (`<image stem>_keypoints.json`, as the stage reads them); returns
    the number of people written."""
    n = 0
    for frame in keypoints.frames:
        path = folder / f"{Path(frame.image).with_suffix('')}_keypoints.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        people = [{"pose_keypoints_2d": openpose_body25(p.xy(), p.conf())} for p in frame.people]
        path.write_text(json.dumps({"version": 1.3, "people": people}))
        n += len(people)
    return n


def _linked_copy(src: Path, dst: Path) -> None:
    linked_copy(src, dst)
    for key in (keys.HUMANS, keys.HUMANS_KEYPOINTS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.HUMANS_REPORT):
        (dst / key).unlink(missing_ok=True)  # a fresh run, and a failed one leaves no stale answer


def variant_options(base: dict[str, Any], variant: HumansVariant, layout: str | None = None) -> dict[str, Any]:
    """The demo's pipeline options with the variant's humans overrides and the shared OpenPose keypoints; `layout`:
    the detections' own keypoint layout, whose per-layout multi-shot settings the OpenPose files' layout (body25)
    takes, so the variant fits the 2D as the demo's run did."""
    humans = deep_merge(base.get("humans", {}), variant.humans)
    if layout is not None:
        conf = HumansStageConfig.model_validate(deep_merge(HUMANS_PRESETS[base.get("preset", "default")], humans))
        shift = conf.multishot.seated_hip_shift
        humans = deep_merge(humans, {"multishot": {"seated_hip_shift": {**shift, "body25": shift.get(layout, 0.0)}}})
    humans = deep_merge(humans, {"keypoints": {"source": "openpose", "openpose_layout": "body25"}})
    return deep_merge(base, {"humans": humans})


def score_variant(result: Path, variant: HumansVariant, truth: SyntheticTruth) -> dict[str, Any]:
    """The variant's figures: its multi-shot fits, its monocular fits across the cut, its re-ID."""
    store = LocalStore(result)
    estimated = store.get_model(keys.CAMERAS, CamerasFile)
    _, sim = score_cameras(estimated, truth)
    if sim is None:
        raise ValueError("too few registered cameras to align the result with the truth")
    humans = fits_in_world(store.get_model(keys.HUMANS, HumansFile), estimated,
                           frozenset(variant.camera_frame_methods))
    people, _ = score_people(humans, truth, sim)
    keypoints = store.get_model(keys.HUMANS_KEYPOINTS, KeypointsFile)
    return {"multishot": next((p for p in people if p.method == "multishot"), None),
            "monocular": score_cross_shot(humans, estimated, truth, sim, "monocular"),
            "reid": score_reid(store.get_model(keys.HUMANS_REID, ReidFile), keypoints, truth)}


def run_ablations(demo_dir: Path, out: Path, truth: SyntheticTruth, base_options: dict[str, Any],
                  variants: list[HumansVariant] | None = None, progress: bool = False) -> AblationReport:
    """Each variant on its own linked copy of `demo_dir/result` under `out/<name>/result`."""
    from services.pipeline.embedded import run_embedded

    demo_dir, out = Path(demo_dir), Path(out)
    source = LocalStore(demo_dir / "result")
    keypoints = source.get_model(keys.HUMANS_KEYPOINTS, KeypointsFile)
    episode = out / "episode"  # the OpenPose files are all the stage reads from the episode folder here
    shutil.rmtree(episode, ignore_errors=True)
    detected = write_openpose(keypoints, episode / "openpose")
    layouts = {p.source for f in keypoints.frames for p in f.people}
    layout = layouts.pop() if len(layouts) == 1 else None
    variants = variants if variants is not None else humans_variants(truth.width, truth.height)
    results = []
    for variant in variants:
        result = out / variant.name / "result"
        _linked_copy(demo_dir / "result", result)
        t0 = time.perf_counter()
        row: dict[str, Any] = {"name": variant.name, "rows": variant.rows, "options": {}}
        try:
            row["options"] = options = variant_options(base_options, variant, layout)
            run_embedded(episode, result, [Stage.HUMANS], options=options, progress=progress)
            row.update(score_variant(result, variant, truth))
        except Exception as exc:  # noqa: BLE001 - a failed variant is a row saying why; the others still run
            row["failed"] = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}"
            print(f"variant {variant.name} failed: {type(exc).__name__}: {exc}")
        results.append(VariantResult(seconds=time.perf_counter() - t0, **row))
        if progress:
            print(f"variant {variant.name}: {results[-1].seconds:.0f} s")
    ours = next((r for r in results if r.name == "ours" and r.failed is None), None)
    baselines = score_reid_baselines(LocalStore(out / "ours" / "result"), truth) if ours else {}
    return AblationReport(variants=results, reid_baselines=baselines, keypoints_detected=detected)
