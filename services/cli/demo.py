"""`sitcoms3d demo`: a generated sitcom episode with truth, reconstructed by the whole pipeline (ingest -> sfm
-> nerf -> humans -> analytics through the embedded runner `sitcoms3d run` uses), then scored and drawn.

Layout under OUT: episode/ (the pipeline's input), video/episode.mp4, truth/ (never shown to the pipeline),
result/ (the store: every stage's artifacts), demo_report.json, pictures/ (topdown.png, shots/<shot>.png,
nerf_vs_truth.png). A stage that fails stops the run: what was made before it stays, the figures of the
stages that ran are still scored, and the exit code is 1."""

from __future__ import annotations

import json
import shutil
import time
import traceback
from pathlib import Path

from pydantic import BaseModel

from services.pipeline.embedded import run_embedded
from shared.contracts.jobs import Stage
from shared.synthetic.sitcom import SitcomEpisodeConfig, generate_sitcom_episode

PIPELINE = (Stage.INGEST, Stage.SFM, Stage.NERF, Stage.HUMANS, Stage.ANALYTICS)


class DemoVariant(BaseModel):
    """The episode and the pipeline options of one demo size (the product's `quick` preset: its NeRF trains to a
    number of steps, so a busy machine takes longer for the same result instead of a worse one)."""

    episode: SitcomEpisodeConfig
    options: dict


DEFAULT = DemoVariant(episode=SitcomEpisodeConfig(),
                      options={"preset": "quick", "nerf": {"heldout_renders": 3}})
QUICK = DemoVariant(
    episode=SitcomEpisodeConfig(n_actors=2, n_cameras=3, n_shots=4, shot_seconds=(1.0, 2.0), width=480, height=270,
                                fps=2.0),
    options={"preset": "quick", "nerf": {"heldout_renders": 2, "video": False, "mesh": False,
                                         "trainer": {"max_steps": 300}}})


def _fmt(value, unit: str = "", digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}f}{unit}"
    return f"{value}{unit}"


def report_rows(score) -> list[tuple[str, str, str]]:
    """(section, figure, value) rows of an EpisodeScore, in the order of the pipeline."""
    c = score.cameras
    rows = [("cameras", "frames registered", f"{c.registered} / {c.frames}"),
            ("cameras", "median rotation error", _fmt(c.median_rotation_deg, " deg", 3)),
            ("cameras", "median centre error", _fmt(None if c.median_centre_error_m is None
                                                    else 100 * c.median_centre_error_m, " cm")),
            ("cameras", "median focal error", _fmt(c.median_focal_error_pct, " %"))]
    for label, s in (("NeRF renders", score.set), ("NeRF density grid", score.set_grid)):
        if s is not None:
            rows += [("set", f"{label}: relative depth error (median, {s.renders} frames)",
                      _fmt(None if s.median_relative_depth_error is None else 100 * s.median_relative_depth_error,
                           " %"))]
    if score.detections is not None:
        d = score.detections
        rows += [("2D", "people detected", f"{d.detected} / {d.true_people} ({d.false_detections} false)"),
                 ("2D", "keypoint PCK@0.5 (torso)", _fmt(None if d.pck_at_0_5 is None else 100 * d.pck_at_0_5, " %"))]
    for p in score.people:
        rows += [(f"people ({p.method})", "fits matched to an actor", f"{p.matched} / {p.fits}"),
                 (f"people ({p.method})", "MPJPE (aligned world)", _fmt(p.mpjpe_mm, " mm", 0)),
                 (f"people ({p.method})", "PA-MPJPE", _fmt(p.pa_mpjpe_mm, " mm", 0)),
                 (f"people ({p.method})", "root-relative MPJPE", _fmt(p.root_relative_mpjpe_mm, " mm", 0)),
                 (f"people ({p.method})", "pelvis top-down error (median)", _fmt(p.pelvis_top_down_error_cm, " cm", 1))]
    if score.reid is not None:
        r = score.reid
        rows += [("re-ID", f"precision / recall / F1 ({r.shot_changes} shot changes, {r.true_pairs} true pairs)",
                  f"{r.precision:.3f} / {r.recall:.3f} / {r.f1:.3f}")]
    if score.heights is not None:
        h = score.heights
        rows += [("heights", f"median abs. error ({h.tracks} tracks)", _fmt(h.median_abs_error_cm, " cm", 1)),
                 ("heights", "median abs. error, heights from a shot change", _fmt(h.median_abs_error_cm_shot_change,
                                                                                 " cm", 1)),
                 ("heights", "  the same with the true world scale", _fmt(h.median_abs_error_cm_shot_change_true_scale,
                                                                        " cm", 1)),
                 ("heights", "  scale-free (ratios between the cast)", _fmt(h.median_relative_error_pct_shot_change,
                                                                          " %", 1))]
    if score.applications is not None:
        from evaluation.episode.applications import application_rows

        rows += application_rows(score.applications)
    return rows


def nerf_time_rows(result_dir: Path) -> list[tuple[str, str, str]]:
    """The NeRF stage's training and render times (nerf/training.json), renders as a share of training."""
    from shared.contracts import artifacts as keys
    from shared.contracts.scene import NerfTraining

    path = Path(result_dir) / keys.NERF_TRAINING
    if not path.is_file():
        return []
    t = NerfTraining.model_validate_json(path.read_text())
    rows = [("time", f"NeRF training ({t.steps} steps, shared machine)", f"{t.train_seconds:.0f} s")]
    r = t.renders
    if r is not None:
        share = lambda s: f"{s:.1f} s ({100 * s / t.train_seconds:.0f} % of training)" if t.train_seconds else f"{s:.1f} s"  # noqa: E731
        rows.append(("time", f"NeRF held-out renders ({r.heldout_views} views)", share(r.heldout_seconds)))
        if r.orbit_frames:
            w, h = r.orbit_size or (0, 0)
            rows.append(("time", f"NeRF orbit video ({r.orbit_frames} frames, {w}x{h})", share(r.orbit_seconds)))
    return rows


def print_table(rows: list[tuple[str, str, str]]) -> None:
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    for section, name, value in rows:
        print(f"  {section:<{w0}}  {name:<{w1}}  {value}")


def run_demo(out: Path, seed: int = 0, progress: bool = True, quick: bool = False,
             variant: DemoVariant | None = None) -> int:
    """Generate, run every stage, score, draw; 0 when every stage ran, 1 when one failed (named on stdout and in
    demo_report.json's `failed`). `variant`: another episode size and options than DEFAULT / QUICK."""
    from evaluation.episode import score_episode
    from evaluation.episode.pictures import draw_pictures

    variant = variant or (QUICK if quick else DEFAULT)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    for stale in ("episode", "truth", "video", "result", "pictures"):
        shutil.rmtree(out / stale, ignore_errors=True)  # a fresh episode: nothing of an earlier run is reused
    episode = generate_sitcom_episode(out, variant.episode.model_copy(update={"seed": seed}), progress=progress)
    timings["generate"] = time.perf_counter() - t0
    truth = episode.truth
    print(f"generated {len(truth.frames)} frames, {len(truth.shots)} shots, {len(truth.actors)} actors in "
          f"{timings['generate']:.1f} s under {episode.episode_dir}")
    failed = None
    for stage in PIPELINE:
        t = time.perf_counter()
        try:
            run_embedded(episode.episode_dir, out / "result", [stage], options=variant.options, progress=progress)
        except Exception as exc:  # noqa: BLE001 - any failure: say which stage and why, keep what exists
            failed = {"stage": stage.value, "error": f"{type(exc).__name__}: {exc}",
                      "traceback": traceback.format_exc(limit=6)}
            print(f"\nstage {stage.value} failed: {type(exc).__name__}: {exc}")
            break
        finally:
            timings[stage.value] = time.perf_counter() - t
    t = time.perf_counter()
    score = score_episode(out / "result", truth, episode.truth_path.parent)
    pictures = draw_pictures(out, truth, score)
    timings["score_and_pictures"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    rows = report_rows(score)
    rows += [("time", f"{k} (shared machine)", f"{v:.0f} s") for k, v in timings.items()]
    nerf_times = nerf_time_rows(out / "result")
    rows += nerf_times
    print("\nsitcoms3d demo: the pipeline against the episode's truth (3D after a similarity alignment of the cameras)")
    print_table(rows)
    report = {"episode": variant.episode.model_copy(update={"seed": seed}).model_dump(mode="json"),
              "options": variant.options, "failed": failed, "seconds": timings, "score": score.model_dump(mode="json"),
              "nerf_times": [{"figure": name, "value": value} for _, name, value in nerf_times],
              "pictures": [str(p.relative_to(out)) for p in pictures]}
    (out / "demo_report.json").write_text(json.dumps(report, indent=1))
    print(f"\nartifacts: {out / 'result'}  truth: {out / 'truth'}  pictures: {out / 'pictures'}  "
          f"report: {out / 'demo_report.json'}")
    return 1 if failed else 0
