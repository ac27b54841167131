"""`sitcoms3d` command line: run (embedded, no Redis), demo, report, generate, serve, worker, sweep, scene-glb,
openapi, submit (to a server), api-key, edit and orbit-people (on a run's output)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from services.cli.editing import add_editing_commands
from services.cli.remote import add_remote_commands
from shared.contracts.jobs import Stage
from shared.errors import Sitcoms3dError


def _cmd_run(args: argparse.Namespace) -> int:
    from services.pipeline.embedded import run_embedded
    from services.pipeline.options import parse_options

    options = parse_options(args.options)  # before any stage runs: a bad key exits 2, naming it
    written = run_embedded(Path(args.episode_dir), Path(args.out), args.stages.split(","),
                           Path(args.cameras) if args.cameras else None, options, progress=not args.quiet)
    for stage, keys in written.items():
        print(f"{stage}: {len(keys)} artifacts under {args.out}")
    print(f"cameras: {Path(args.out) / 'cameras.json'}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from services.cli.demo import run_demo

    return run_demo(Path(args.out), seed=args.seed, progress=not args.quiet, quick=args.quick)


def _cmd_report(args: argparse.Namespace) -> int:
    from services.cli.report import run_report

    benches = None if args.benches == "all" else {b for b in args.benches.split(",") if b and b != "none"}
    return run_report(Path(args.out), quick=args.quick, seed=args.seed, progress=not args.quiet,
                      demo_dir=None if args.demo is None else Path(args.demo), benches=benches)


def _cmd_generate(args: argparse.Namespace) -> int:
    from shared.synthetic.sitcom import SitcomSeasonConfig, generate_season, generate_sitcom_episode, sitcom_config

    config = sitcom_config({"seed": args.seed})
    if args.season:
        episodes = generate_season(Path(args.out), SitcomSeasonConfig(), progress=not args.quiet)
        print(f"{len(episodes)} episodes, {sum(len(e.truth.shot_changes) for e in episodes)} shot changes under "
              f"{args.out}")
    else:
        episode = generate_sitcom_episode(Path(args.out), config, progress=not args.quiet)
        print(f"{len(episode.truth.frames)} frames under {episode.episode_dir}, truth {episode.truth_path}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from shared.config import Settings
    from shared.logs import configure_logging

    log_format = Settings().log_format
    configure_logging(log_format)

    # In-flight requests get this long after SIGTERM; a render checks its own time budget between bands.
    uvicorn.run("services.api.main:create_app", factory=True, host=args.host, port=args.port, workers=args.workers,
                timeout_graceful_shutdown=args.graceful_shutdown_s,
                log_config=None if log_format == "json" else uvicorn.config.LOGGING_CONFIG)
    return 0


def _cmd_worker(args: argparse.Namespace) -> int:
    from services.pipeline.registry import parse_stages

    queues = [s.value for s in parse_stages(q.strip() for q in args.queue.split(",") if q.strip())]
    argv = [sys.executable, "-m", "celery", "-A", "services.worker.celery_worker", "worker", "-Q", ",".join(queues),
            "--concurrency", str(args.concurrency), "--loglevel", args.loglevel, "-n", f"{'+'.join(queues)}@%h"]
    os.execv(sys.executable, argv)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from services.worker.sweep import sweep
    from shared.config import Settings
    from shared.jobs.repository import JobRepository
    from shared.store import build_store

    settings = Settings()
    report = sweep(settings, JobRepository.from_url(settings.redis_url), build_store(settings))
    print(report.model_dump_json(indent=1))
    return 0


def _cmd_scene_glb(args: argparse.Namespace) -> int:
    import tempfile

    from services.humans import exports
    from services.humans.config import HumansStageConfig
    from services.humans.stage import build_body_model
    from shared.contracts import artifacts as keys
    from shared.contracts.cameras import CamerasFile
    from shared.contracts.humans import HumansFile
    from shared.errors import MissingArtifact
    from shared.store.local import LocalStore

    store = LocalStore(Path(args.run_dir))
    for key, stage in ((keys.CAMERAS, "sfm"), (keys.HUMANS, "humans")):
        if not store.exists(key):
            raise MissingArtifact(f"{Path(args.run_dir) / key} is missing: run the {stage} stage into that folder first")
    doc = store.get_model(keys.HUMANS, HumansFile)
    cameras = store.get_model(keys.CAMERAS, CamerasFile)
    frame = args.frame or exports.default_scene_frame(doc)
    exports.scene_frame(doc, cameras, frame)  # an unknown frame is refused before the body model loads
    model = build_body_model(HumansStageConfig(body_model=exports.body_model_option(doc.body_model)))
    with tempfile.TemporaryDirectory() as tmp:
        data = exports.scene_glb_from_store(store, model, doc, cameras, Path(tmp), frame)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    print(f"wrote {out}: the set, {len(cameras.registered())} cameras and the people of {frame}")
    return 0


def _cmd_openapi(args: argparse.Namespace) -> int:
    from services.api.openapi import write_spec

    path = write_spec(Path(args.out))
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sitcoms3d", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run stages on an episode folder in this process (no Redis)")
    run.add_argument("episode_dir")
    run.add_argument("--out", required=True, help="output folder; cameras.json lands at OUT/cameras.json")
    run.add_argument("--stages", default="sfm",
                     help="comma-separated stages (default: sfm); the stages they require run too, unless OUT "
                          "already holds their output")
    run.add_argument("--cameras", help="known cameras.json (sitcoms3d.cameras/v1): the sfm stage uses them instead "
                                       "of reconstructing")
    run.add_argument("--options", help='JSON: a preset and per-stage overrides, e.g. '
                                       '\'{"preset": "quick", "sfm": {"max_image_size": 1200}}\'')
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.set_defaults(func=_cmd_run)

    demo = sub.add_parser("demo", help="generate a sitcom episode with truth, run ingest, sfm, nerf and humans on it, "
                                       "score every stage")
    demo.add_argument("--out", default="out/demo")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quiet", action="store_true")
    demo.add_argument("--quick", action="store_true", help="a smaller episode and shorter NeRF training")
    demo.set_defaults(func=_cmd_demo)

    report = sub.add_parser("report", help="run the demo and write it up: OUT/report.md (tables, pictures) and "
                                           "OUT/report.json")
    report.add_argument("--out", default="out/report")
    report.add_argument("--seed", type=int, default=0)
    report.add_argument("--quick", action="store_true", help="the demo's smaller episode")
    report.add_argument("--demo", default=None, help="a finished demo folder to write up instead of running the demo")
    report.add_argument("--benches", default="all",
                        help="reference benchmarks of bench/suite.py to run after the episode: all (default), none, "
                             "or comma-separated names (sfm_fox,nerf_fox,keypoints,...)")
    report.add_argument("--quiet", action="store_true")
    report.set_defaults(func=_cmd_report)

    gen = sub.add_parser("generate", help="generate a sitcom episode (or --season) with its truth")
    gen.add_argument("--out", default="out/sitcom")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--season", action="store_true", help="several episodes of one set, >= 300 shot changes")
    gen.add_argument("--quiet", action="store_true")
    gen.set_defaults(func=_cmd_generate)

    serve = sub.add_parser("serve", help="start the HTTP API (configuration from SITCOMS3D_* variables)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--workers", type=int, default=1)
    serve.add_argument("--graceful-shutdown-s", type=int, default=15,
                       help="after SIGTERM, how long in-flight requests may finish")
    serve.set_defaults(func=_cmd_serve)

    worker = sub.add_parser("worker", help="start a Celery worker for one or more stage queues")
    worker.add_argument("--queue", required=True, help=f"{', '.join(s.value for s in Stage)} (comma-separated for several)")
    worker.add_argument("--concurrency", type=int, default=1)
    worker.add_argument("--loglevel", default="INFO")
    worker.set_defaults(func=_cmd_worker)

    sweep = sub.add_parser("sweep", help="remove what killed workers and uploads left behind (one pass; workers run "
                                         "it every SITCOMS3D_SWEEP_INTERVAL_S)")
    sweep.set_defaults(func=_cmd_sweep)

    scene = sub.add_parser("scene-glb", help="one GLB of a run's set, cameras and the people of a frame (+Y up; metres "
                                             "where humans.json knows the world's scale)")
    scene.add_argument("run_dir", help="the folder a run wrote (holds cameras.json and humans/humans.json)")
    scene.add_argument("--frame", help="image_name of the frame whose people to show (default: the registered frame "
                                       "with the most fitted people)")
    scene.add_argument("--out", default="scene.glb")
    scene.set_defaults(func=_cmd_scene_glb)

    spec = sub.add_parser("openapi", help="write the served OpenAPI document")
    spec.add_argument("--out", default="api-spec/openapi.json")
    spec.set_defaults(func=_cmd_openapi)

    add_remote_commands(sub)
    add_editing_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except Sitcoms3dError as exc:
        print(f"error [{exc.code.value}]: {exc.message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
