"""JSON logs: one object per line, carrying the job, tenant and stage of the job a line was written for."""

from __future__ import annotations

import io
import json
import logging

from shared.logs import apply_format, job_log_context


def test_json_lines_carry_the_job_context_only_inside_it():
    stream = io.StringIO()
    handler = logging.StreamHandler(stream)
    apply_format(handler, "json")
    log = logging.getLogger("sitcoms3d.test.logs")
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    try:
        with job_log_context(job_id="job_1", tenant="acme", stage="sfm"):
            log.warning("registered %d of %d", 17, 18)
            try:
                raise ValueError("boom")
            except ValueError:
                log.exception("stage failed")
        log.info("idle")
    finally:
        log.removeHandler(handler)
    first, second, third = (json.loads(line) for line in stream.getvalue().splitlines() if line.startswith("{"))
    assert first["message"] == "registered 17 of 18" and first["level"] == "WARNING"
    assert (first["job_id"], first["tenant"], first["stage"]) == ("job_1", "acme", "sfm")
    assert "ValueError: boom" in second["exception"] and second["job_id"] == "job_1"
    assert "job_id" not in third and third["message"] == "idle"
