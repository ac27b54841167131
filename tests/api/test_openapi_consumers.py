"""api-spec/openapi.json handed to third-party consumers: a resolving validator and a client generator.

Consumers: openapi-spec-validator 0.9.0 (validates OpenAPI 3.1 and follows every $ref) and openapi-python-client
0.29.1 (generates a typed httpx client; the generated client drives a live server in tests/e2e/test_e2e_workers.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from openapi_spec_validator import validate
from openapi_spec_validator.readers import read_from_filename

from tests.conftest import REPO_ROOT

SPEC = REPO_ROOT / "api-spec" / "openapi.json"
# What openapi-python-client 0.29.1 cannot express and says so: binary image responses (image/png of /render) are
# left out of the generated function's parsed result (the raw bytes stay in `Response.content`).
KNOWN_GENERATOR_LIMITS = ("Unsupported content_type image/png",)


def generate_client(out_dir: Path) -> tuple[Path, str]:
    """Run openapi-python-client on the committed spec; the package folder and the generator's output."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run([str(Path(sys.executable).parent / "openapi-python-client"), "generate", "--path", str(SPEC),
                           "--meta", "none", "--output-path", str(out_dir / "sitcoms3d_generated"), "--overwrite"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return out_dir / "sitcoms3d_generated", done.stdout + done.stderr


def test_the_spec_validates_with_every_ref_resolved():
    spec, base_uri = read_from_filename(str(SPEC))
    validate(spec, base_uri=base_uri)  # raises on an unresolvable $ref or an invalid document
    text = SPEC.read_text()
    refs = {r.split('"')[0] for r in text.split('"$ref": "#/components/schemas/')[1:]}
    assert refs <= set(json.loads(text)["components"]["schemas"]), refs - set(json.loads(text)["components"]["schemas"])


def test_binary_responses_are_declared():
    paths = json.loads(SPEC.read_text())["paths"]
    render = paths["/v1/episodes/{episode_id}/render"]["post"]["responses"]["200"]["content"]
    artifact = paths["/v1/jobs/{job_id}/artifacts/{key}"]["get"]["responses"]["200"]["content"]
    assert render["image/png"]["schema"] == {"type": "string", "format": "binary"}
    assert "application/octet-stream" in artifact


def test_a_client_generates_from_the_spec_without_dropping_a_schema(tmp_path):
    package, log = generate_client(tmp_path)
    problems = [line for line in log.splitlines() if line.startswith(("Unable to", "Failure", "Cannot parse"))]
    assert all(any(limit in p for limit in KNOWN_GENERATOR_LIMITS) for p in problems), log
    models = {p.stem for p in (package / "models").glob("*.py")}
    assert {"episode_create", "pipeline_options", "nerf_stage_config", "humans_stage_config", "cameras_file",
            "job_out", "error_response"} <= models
