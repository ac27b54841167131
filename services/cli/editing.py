"""`sitcoms3d edit` (remove a person from a frame, or insert an object) and `sitcoms3d orbit-people` (an orbit video
of one moment with its people) on a run's output folder (`sitcoms3d run ... --stages nerf,humans`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from pydantic import TypeAdapter, ValidationError

from services.pipeline.options import describe_validation_error
from shared.contracts import artifacts as keys
from shared.contracts.editing import EditRequest
from shared.errors import InputError, MissingArtifact

PRIMITIVES = ("box", "sphere", "cylinder")


def _vec3(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not three comma-separated numbers") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: need three comma-separated numbers (x,y,z)")
    return values


def _object(spec: str, size: list[float]) -> dict:
    if spec in PRIMITIVES:
        return {"source": "primitive", "shape": spec, "size": size}
    path = Path(spec)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("glb", "obj"):
        raise InputError(f"--insert takes {', '.join(PRIMITIVES)} or a .glb / .obj file, not {spec!r}")
    if not path.is_file():
        raise InputError(f"no mesh file {spec}")
    import base64

    return {"source": "mesh", "format": fmt, "data_base64": base64.b64encode(path.read_bytes()).decode()}


def edit_request(args: argparse.Namespace) -> EditRequest:
    """The typed request the options describe (the same the HTTP API takes); InputError naming a bad value."""
    if (args.remove_track is None) == (args.insert is None):
        raise InputError("give exactly one of --remove-track N or --insert MESH")
    if args.remove_track is not None:
        body: dict = {"kind": "remove_person", "frame": args.frame, "track_id": args.remove_track,
                      "render_downscale": args.render_downscale}
    else:
        if args.at is None:
            raise InputError("--insert needs --at x,y,z (the object's position)")
        body = {"kind": "insert_object", "frame": args.frame, "object": _object(args.insert, args.size),
                "pose": {"position": args.at, "rotation_deg": args.rotate, "scale": args.scale, "unit": args.unit},
                "colour": args.colour, "render_downscale": args.render_downscale}
    try:
        return TypeAdapter(EditRequest).validate_python(body)
    except ValidationError as exc:
        raise InputError(describe_validation_error(exc)) from None


def _loaded_nerf(out: Path):
    from services.nerf.trainer import load_checkpoint

    path = out / keys.NERF_CHECKPOINT
    if not path.is_file():
        raise MissingArtifact(f"{path} is missing: run the nerf stage first")
    return load_checkpoint(path, "cpu")


def _cmd_edit(args: argparse.Namespace) -> int:
    import cv2

    from services.editing.episode import (appearance_index, apply_edit, build_body_model, frame_scene,
                                          nerf_set_renderer)
    from services.nerf.export import appearance_of
    from shared.store.local import LocalStore

    request = edit_request(args)  # before anything loads: a bad option exits 2 at once
    out = Path(args.run_dir)
    store = LocalStore(out)
    scene = frame_scene(store, request.frame)
    loaded = _loaded_nerf(out)
    app = appearance_of(loaded.model, appearance_index(loaded.image_names, scene.cameras, request.frame))
    image = apply_edit(request, scene, lambda: build_body_model(scene.body_model), nerf_set_renderer(loaded.model, app))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise InputError(f"could not write {args.out} (a .png path is expected)")
    print(f"wrote {args.out}")
    return 0


def _cmd_orbit_people(args: argparse.Namespace) -> int:
    from services.editing.episode import build_body_model, frame_people, nerf_set_renderer, read_cameras, read_humans
    from services.editing.meshes import body_meshes
    from services.editing.people_render import people_orbit_video
    from shared.store.local import LocalStore

    out = Path(args.run_dir)
    store = LocalStore(out)
    cameras = read_cameras(store)
    humans = read_humans(store)
    people = frame_people(humans, args.frame)
    loaded = _loaded_nerf(out)
    meshes = body_meshes(build_body_model(humans.body_model), people, humans.world_scale) if people else []
    path = people_orbit_video(nerf_set_renderer(loaded.model, None), cameras, loaded.model.scene_box.center, meshes,
                              [p.track_id for p in people], Path(args.out), args.frames, args.width)
    print(f"wrote {path} ({len(people)} people of {args.frame})")
    return 0


def add_editing_commands(sub) -> None:
    edit = sub.add_parser("edit", help="edit one frame of a run: remove a person (--remove-track) or insert an "
                                       "object (--insert); needs the nerf and humans stages")
    edit.add_argument("run_dir", help="the run's output folder (sitcoms3d run --out)")
    edit.add_argument("--frame", required=True, help="the frame's image_name, e.g. images/shot000_00.png")
    edit.add_argument("--remove-track", type=int, help="the track id of the person to remove (humans.json)")
    edit.add_argument("--insert", help=f"{' / '.join(PRIMITIVES)} or a .glb / .obj file")
    edit.add_argument("--at", type=_vec3, help="x,y,z of the object's origin (world units, or metres with --unit m)")
    edit.add_argument("--rotate", type=_vec3, default=[0.0, 0.0, 0.0], help="rx,ry,rz in degrees (XYZ)")
    edit.add_argument("--scale", type=float, default=1.0)
    edit.add_argument("--size", type=_vec3, default=[1.0, 1.0, 1.0], help="a primitive's extents before --scale")
    edit.add_argument("--unit", choices=("world", "m"), default="world")
    edit.add_argument("--colour", type=lambda t: [int(round(v)) for v in _vec3(t)], default=[200, 60, 40],
                      help="r,g,b 0..255")
    edit.add_argument("--render-downscale", type=float, default=2.0,
                      help="the NeRF rendered at 1/k of the frame's resolution and resized back (1..8)")
    edit.add_argument("--out", required=True, help="the edited frame (.png)")
    edit.set_defaults(func=_cmd_edit)

    orbit = sub.add_parser("orbit-people", help="an H.264 orbit video of the set with one frame's fitted people")
    orbit.add_argument("run_dir")
    orbit.add_argument("--frame", required=True, help="the moment: an image_name of humans.json")
    orbit.add_argument("--frames", type=int, default=24)
    orbit.add_argument("--width", type=int, default=160)
    orbit.add_argument("--out", required=True, help="the video (.mp4)")
    orbit.set_defaults(func=_cmd_orbit_people)
