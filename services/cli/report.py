"""`sitcoms3d report [--quick]`: the demo's run on the generated sitcom episode, written up as Markdown
(`report.md`, tables and pictures) and JSON (`report.json`, every number).

What it has today: the sitcom episode's figures (cameras, set, 2D, people per fit method, re-ID, heights,
timings), measured in one run on this machine. The paper-shaped ablation rows (E_glob, shape prior, structure
term removed; contextual monocular variants) and the re-ID baselines without 3D of issue 12 are not in it yet."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

from services.cli.demo import report_rows, run_demo


def _table(header: tuple[str, ...], rows: list[tuple]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def write_report(demo_dir: Path, out: Path) -> tuple[Path, Path]:
    """report.md and report.json under `out` from a finished demo folder (its demo_report.json)."""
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
    lines += ["", "## Time (s)", ""] + _table(("step", "seconds"), [(k, round(v, 1)) for k, v in demo["seconds"].items()])
    lines += ["", "## Pictures", ""] + [f"![{p}]({os.path.relpath(demo_dir / p, out)})" for p in demo["pictures"]]
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "report.md", out / "report.json"
    md.write_text("\n".join(lines) + "\n")
    js.write_text(json.dumps({"sitcom_episode": demo, "machine": machine}, indent=1))
    return md, js


def run_report(out: Path, quick: bool = False, seed: int = 0, progress: bool = True) -> int:
    out = Path(out)
    code = run_demo(out / "demo", seed=seed, progress=progress, quick=quick)
    md, js = write_report(out / "demo", out)
    print(f"report: {md}  numbers: {js}")
    return code
