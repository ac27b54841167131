"""`sitcoms3d report [--quick]`: the demo's run on the generated sitcom episode, written up as Markdown
(`report.md`, tables and pictures) and JSON (`report.json`, every number).

The sitcom episode's figures (cameras, set, 2D, people per fit method, re-ID, heights, timings) and the
paper-shaped tables (evaluation/episode/ablations.py): calibrated multi-shot with each term removed, contextual
monocular with each context added, re-ID against baselines without 3D; then the reference benchmarks of bench/
(bench/suite.py: SfM and NeRF on fox, the 2D front end, pose2sim, Panoptic, H36M, the applications' benches),
each in its own process, with its printed table. All measured in one run on this machine.
`--demo DIR` writes the report from a finished demo folder instead of running the demo first; `--benches` picks
the benchmarks (`none` for none)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

from services.cli.demo import report_rows, run_demo
from shared.errors import InputError


def _table(header: tuple[str, ...], rows: list[tuple]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def _r(value: float | None, scale: float = 1.0, digits: int = 1) -> str:
    return "-" if value is None else f"{scale * value:.{digits}f}"


def _variant_rows(ablations, table: str, cells) -> list[tuple]:
    """One row per variant in `table`: its label, then `cells`(its score), "failed" or "no fits"."""
    rows = []
    for v in ablations.variants:
        if table in v.rows:
            score = getattr(v, table)
            rows.append((v.rows[table], *(("failed",) if v.failed else ("no fits",) if score is None
                                          else cells(score))))
    return rows


def ablation_tables(ablations) -> list[str]:
    """The paper-shaped tables of an AblationReport (Markdown lines)."""
    lines = ["## Calibrated multi-shot (fits at the shot changes)", "",
             "Each row reruns the humans stage on the same SfM and NeRF output with the same detected 2D "
             "(evaluation/episode/ablations.py).", ""]
    lines += _table(("method", "fits matched", "MPJPE mm", "PA-MPJPE mm", "root-rel. MPJPE mm",
                     "pelvis top-down cm"),
                    _variant_rows(ablations, "multishot", lambda m: (
                        f"{m.matched} / {m.fits}", *(_r(getattr(m, k), 1, 0) for k in (
                            "mpjpe_mm", "pa_mpjpe_mm", "root_relative_mpjpe_mm")), _r(m.pelvis_top_down_error_cm))))
    lines += ["", "## Contextual monocular (monocular fits, judged from across the shot change)", "",
              "Cross-shot PCK@0.5: the fit projected with the estimated camera across its shot's cut, against the true "
              "joints of the same instant there (evaluation/episode/cross_shot.py).", ""]
    lines += _table(("context", "fits scored", "cross-shot PCK@0.5 %", "pelvis distance error cm", "MPJPE mm"),
                    _variant_rows(ablations, "monocular", lambda m: (
                        f"{m.scored} / {m.fits}", _r(m.pck_at_0_5, 100), _r(m.pelvis_distance_error_cm),
                        _r(m.mpjpe_mm, 1, 0))))
    lines += ["", "## Re-identification at shot changes", ""]
    ours = next((v for v in ablations.variants if v.name == "ours" and v.reid is not None), None)
    rows = [("ours (calibrated multi-shot)", ours.reid)] if ours else []
    rows += [(f"baseline: {name.replace('_', ' ')} (no 3D)", r) for name, r in ablations.reid_baselines.items()]
    lines += _table(("method", "precision", "recall", "F1", "pairs predicted / true"),
                    [(n, f"{r.precision:.3f}", f"{r.recall:.3f}", f"{r.f1:.3f}", f"{r.predicted_pairs} / {r.true_pairs}")
                     for n, r in rows])
    lines += ["", f"Variant run times (s, shared machine; {sum(v.seconds for v in ablations.variants):.0f} in all): "
              + ", ".join(f"{v.name} {v.seconds:.0f}" for v in ablations.variants)]
    return lines


def bench_sections(runs) -> list[str]:
    """The reference benchmarks' section: a summary table, then each one's command and printed table."""
    lines = ["## Reference benchmarks (bench/)", "",
             "Each ran as its own process with the command shown; its full numbers are in report.json `benches`.", ""]
    lines += _table(("benchmark", "what", "status", "seconds"),
                    [(r.name, r.what, r.status + (f" ({r.reason.splitlines()[-1]})" if r.reason else ""),
                      round(r.seconds)) for r in runs])
    for r in runs:
        if r.table:
            lines += ["", f"### {r.name}", "", f"`{r.command}`", "", "```", r.table, "```"]
    return lines


def write_report(demo_dir: Path, out: Path, ablations=None, benches=None) -> tuple[Path, Path]:
    """report.md and report.json under `out` from a finished demo folder (its demo_report.json) and, when given,
    the ablation runs (evaluation.episode.ablations.AblationReport) and the reference benchmarks (bench.suite)."""
    from evaluation.episode import EpisodeScore

    demo = json.loads((demo_dir / "demo_report.json").read_text())
    score = EpisodeScore.model_validate(demo["score"])
    machine = f"{platform.machine()}, {platform.python_version()}, measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
    lines = ["# sitcoms3d evaluation report", "",
             f"Measured in one run on this machine ({machine}); timings on a machine shared with other work are "
             "upper bounds. 3D figures are in the truth's metres after aligning the SfM world to it (rotation: "
             "chordal mean of the camera rotations; scale and translation: the camera centres).", ""]
    if demo.get("failed"):
        lines += [f"**Stage `{demo['failed']['stage']}` failed**: {demo['failed']['error']}", ""]
    e = demo["episode"]
    lines += ["## Generated sitcom episode", "",
              f"{e['n_actors']} actors, {e['n_cameras']} camera rigs, {e['n_shots']} shots, {e['width']}x{e['height']} "
              f"at {e['fps']} fps, seed {e['seed']}; pipeline options `{json.dumps(demo['options'])}`.", ""]
    lines += _table(("section", "figure", "value"), report_rows(score))
    lines += ["", "## People by fit method", ""]
    lines += _table(("method", "fits", "matched", "MPJPE mm", "PA-MPJPE mm", "root-rel. MPJPE mm", "pelvis top-down cm"),
                    [(p.method, p.fits, p.matched, *(None if v is None else round(v, 1) for v in (
                        p.mpjpe_mm, p.pa_mpjpe_mm, p.root_relative_mpjpe_mm, p.pelvis_top_down_error_cm)))
                     for p in score.people])
    if score.heights is not None:
        lines += ["", "## Heights per track", ""]
        lines += _table(("track", "actor", "height m", "true m", "error cm", "from"),
                        [(r["track_id"], r["actor_id"], round(r["height_m"], 3), round(r["true_height_m"], 3),
                          round(r["error_cm"], 1), r["source"]) for r in score.heights.per_track])
    if ablations is not None:
        lines += [""] + ablation_tables(ablations)
    if benches:
        lines += [""] + bench_sections(benches)
    lines += ["", "## Time (s)", ""] + _table(("step", "seconds"), [(k, round(v, 1)) for k, v in demo["seconds"].items()])
    lines += ["", "## Pictures", ""] + [f"![{p}]({os.path.relpath(demo_dir / p, out)})" for p in demo["pictures"]]
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "report.md", out / "report.json"
    md.write_text("\n".join(lines) + "\n")
    numbers = {"sitcom_episode": demo, "machine": machine}
    if ablations is not None:
        numbers["ablations"] = ablations.model_dump(mode="json")
    if benches:
        numbers["benches"] = [r.model_dump(mode="json") for r in benches]
    js.write_text(json.dumps(numbers, indent=1))
    return md, js


def run_report(out: Path, quick: bool = False, seed: int = 0, progress: bool = True, demo_dir: Path | None = None,
               benches: set[str] | None = None) -> int:
    """The demo (or the finished one in `demo_dir`), the ablations on its result, the reference benchmarks
    (`benches`: their names, None for all, an empty set for none), the report. 1 when a stage of the demo
    failed (the report says which), the demo made no people to ablate, or a benchmark failed (one cut by its time
    limit is listed as such, not a failure)."""
    from bench.suite import SUITE, run_suite
    from evaluation.episode.ablations import run_ablations
    from shared.synthetic.sitcom import load_truth

    out = Path(out)
    unknown = (benches or set()) - {b.name for b in SUITE}
    if unknown:  # before anything runs
        raise InputError(f"unknown benchmarks {sorted(unknown)}; the suite has {[b.name for b in SUITE]}")
    t0 = time.perf_counter()
    code = 0
    if demo_dir is None:
        demo_dir = out / "demo"
        code = run_demo(demo_dir, seed=seed, progress=progress, quick=quick)
    demo_dir = Path(demo_dir)
    if not (demo_dir / "demo_report.json").is_file():
        raise InputError(f"{demo_dir} is not a finished demo folder (no demo_report.json)")
    demo = json.loads((demo_dir / "demo_report.json").read_text())
    ablations = None
    if demo.get("failed") is None and (demo_dir / "result" / "humans" / "keypoints.json").is_file():
        ablations = run_ablations(demo_dir, out / "ablations", load_truth(demo_dir / "truth" / "truth.json"),
                                  demo["options"], progress=progress)
    else:
        print("no ablations: the demo did not finish the humans stage")
        code = 1
    runs = []
    if benches is None or benches:
        runs = run_suite(out / "benches", quick=quick, demo=demo_dir, only=benches, progress=progress)
        code = code or int(any(r.status == "failed" for r in runs))  # one cut by a time limit is listed as such
    md, js = write_report(demo_dir, out, ablations, runs)
    print(f"report: {md}  numbers: {js}  ({time.perf_counter() - t0:.0f} s)")
    return code
