"""`sitcoms3d submit` (an episode folder to a running server, through services.client) and `sitcoms3d api-key`."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the client pulls the API schemas and every stage config: imported when a command runs
    from services.api.schemas import JobOut
    from services.client.http import Sitcoms3dClient

EXIT_JOB_FAILED = 1
EXIT_BAD_INPUT = 2


class ProgressPrinter:
    """One line per change of a stage's state, progress (in 5 % steps) or message."""

    def __init__(self, client: "Sitcoms3dClient") -> None:
        self.client = client
        self.last: dict[str, tuple] = {}

    def __call__(self, pipeline: "JobOut") -> None:
        from services.client.http import stage_jobs

        for job in stage_jobs(self.client, pipeline):
            seen = (job.state, int(job.progress * 20), job.message)
            if self.last.get(job.id) != seen:
                self.last[job.id] = seen
                stage = job.stage.value if job.stage else "pipeline"
                print(f"  {stage:<7} {job.state.value:<9} {job.progress:4.0%}  {job.message}", flush=True)


def cmd_submit(args: argparse.Namespace) -> int:
    from services.client.http import ApiError, ClientConfig, Sitcoms3dClient, stage_jobs
    from services.pipeline.options import parse_options
    from shared.contracts.cameras import CamerasFile
    from shared.contracts.jobs import JobState

    api_key = args.api_key or os.environ.get("SITCOMS3D_API_KEY")
    if not api_key:
        print("error: give --api-key or set SITCOMS3D_API_KEY", file=sys.stderr)
        return EXIT_BAD_INPUT
    options = parse_options(args.options)  # refused here, naming the key, before any upload
    try:
        cameras = CamerasFile.model_validate_json(Path(args.cameras).read_bytes()) if args.cameras else None
    except (OSError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        print(f"error: cameras file {args.cameras}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    config = ClientConfig(base_url=args.server, api_key=api_key, retries=args.retries)
    try:
        with Sitcoms3dClient(config) as client:
            created = client.submit_folder(Path(args.episode_dir), args.stages.split(","), options, cameras)
            print(f"episode {created.episode_id}: pipeline job {created.pipeline_job_id}"
                  f"{'' if created.created else ' (an earlier identical submission)'}")
            if not args.wait:
                return 0
            final = client.wait(created.pipeline_job_id, poll_s=args.poll_s, timeout_s=args.timeout_s,
                                on_update=ProgressPrinter(client))
            print(f"pipeline {final.state.value}" + (f": {final.error.message}" if final.error else ""))
            if final.state != JobState.SUCCEEDED:
                return EXIT_JOB_FAILED
            if args.download:
                for job in stage_jobs(client, final):
                    for artifact in client.artifacts(job.id):
                        client.download(artifact, Path(args.download) / artifact.key)
                print(f"artifacts downloaded to {args.download}")
            return 0
    except (FileNotFoundError, ApiError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT if not isinstance(exc, ApiError) or exc.status < 500 else EXIT_JOB_FAILED
    except TimeoutError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_JOB_FAILED


def cmd_hash_key(args: argparse.Namespace) -> int:
    from services.api.keys import hashed_entry

    print(hashed_entry(args.key, args.tenant))
    return 0


def add_remote_commands(sub: argparse._SubParsersAction) -> None:
    submit = sub.add_parser("submit", help="upload an episode folder to a running server (and wait for its jobs)")
    submit.add_argument("episode_dir")
    submit.add_argument("--server", default=os.environ.get("SITCOMS3D_SERVER", "http://127.0.0.1:8000"))
    submit.add_argument("--api-key", help="default: $SITCOMS3D_API_KEY")
    submit.add_argument("--stages", default="sfm", help="comma-separated stages (default: sfm)")
    submit.add_argument("--options", help="JSON: a preset and per-stage overrides, as for `run`")
    submit.add_argument("--cameras", help="known cameras.json (sitcoms3d.cameras/v1)")
    submit.add_argument("--wait", action="store_true", help="poll until the pipeline job ends, showing progress")
    submit.add_argument("--download", help="with --wait: fetch every artifact into this folder")
    submit.add_argument("--poll-s", type=float, default=2.0)
    submit.add_argument("--timeout-s", type=float, default=None, help="give up waiting after this long (exit 1)")
    submit.add_argument("--retries", type=int, default=5, help="tries after a connection error or 502/503/504")
    submit.set_defaults(func=cmd_submit)

    key = sub.add_parser("api-key", help="print the hashed SITCOMS3D_API_KEYS entry of a key")
    key.add_argument("key")
    key.add_argument("tenant")
    key.set_defaults(func=cmd_hash_key)
