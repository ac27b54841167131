"""Runs `colmap.reconstruct` in a child process (`python -m services.sfm.isolated JOB RESULT`).

A plain subprocess rather than multiprocessing: Celery's prefork children are daemonic and may not fork
multiprocessing children. Progress comes back as JSON lines on stdout; COLMAP's own log goes to a file.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

from services.sfm.colmap import ColmapJob, ColmapResult, reconstruct
from shared.errors import ReconstructionFailed
from shared.stage_context import StageContext, raise_if_cancelled


def _child(job_path: Path, result_path: Path) -> int:
    job = ColmapJob.model_validate_json(job_path.read_text())

    def report(fraction: float, message: str) -> None:
        print(json.dumps({"progress": fraction, "message": message}), flush=True)

    try:
        result = reconstruct(job, report)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises a typed error
        result_path.write_text(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))
        return 1
    result_path.write_text(result.model_dump_json())
    return 0


def _pump(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put(line)
    out.put(None)


def run_isolated(job: ColmapJob, ctx: StageContext, poll_s: float = 0.25) -> ColmapResult:
    job.work_dir.mkdir(parents=True, exist_ok=True)
    job_path = job.work_dir / "colmap_job.json"
    result_path = job.work_dir / "colmap_result.json"
    log_path = job.work_dir / "colmap.log"
    result_path.unlink(missing_ok=True)
    job_path.write_text(job.model_dump_json())
    env = {**os.environ, "GLOG_minloglevel": os.environ.get("GLOG_minloglevel", "1")}
    with open(log_path, "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "services.sfm.isolated", str(job_path), str(result_path)],
                                stdout=subprocess.PIPE, stderr=log, text=True, env=env)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True).start()
        try:
            while True:
                try:
                    line = lines.get(timeout=poll_s)
                except queue.Empty:
                    line = ""
                if line is None:
                    break
                if line.strip():
                    try:
                        msg = json.loads(line)
                        ctx.progress(float(msg["progress"]), str(msg["message"]))
                    except (ValueError, KeyError):
                        pass
                raise_if_cancelled(ctx)
            proc.wait()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if not result_path.exists():
        tail = log_path.read_text(errors="replace")[-2000:]
        raise ReconstructionFailed(f"the COLMAP process died (exit code {proc.returncode}); log tail:\n{tail}")
    data = json.loads(result_path.read_text())
    if "error" in data:
        raise ReconstructionFailed(f"structure-from-motion failed: {data['error']}")
    return ColmapResult.model_validate(data)


if __name__ == "__main__":
    sys.exit(_child(Path(sys.argv[1]), Path(sys.argv[2])))
