"""Pictures of a scored episode: the set from above with true and estimated cameras and people, one frame
per shot with the fitted bodies' joints drawn over it, the NeRF's held-out renders beside the true frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.humans import skeleton
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.synthetic_truth import SyntheticTruth
from evaluation.episode.score import align_cameras
from shared.geometry.conventions import project

COLOURS = [(230, 60, 60), (60, 160, 230), (60, 200, 90), (230, 180, 40), (180, 80, 220)]
HIPS = list(skeleton.HIPS)


def _load(model, path: Path):
    return model.model_validate_json(path.read_text()) if path.exists() else None


def topdown(path: Path, truth: SyntheticTruth, estimated: CamerasFile | None, humans: HumansFile | None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(7, 7))
    room = truth.set.room
    ax.add_patch(Rectangle(room.min[:2], room.max[0] - room.min[0], room.max[1] - room.min[1], fill=False, lw=2))
    for box in truth.set.furniture:
        ax.add_patch(Rectangle(box.min[:2], box.max[0] - box.min[0], box.max[1] - box.min[1], color="0.8"))
        ax.text((box.min[0] + box.max[0]) / 2, (box.min[1] + box.max[1]) / 2, box.name, fontsize=6, ha="center")
    for f in truth.cameras.frames:
        c2w = np.asarray(f.camtoworld)
        ax.arrow(*c2w[:2, 3], *(0.4 * c2w[:2, 2]), color="k", head_width=0.08, alpha=0.5)
    for a in truth.actors:
        pts = np.array([np.mean(np.asarray(p.joints_world)[HIPS], 0) for fr in truth.frames for p in fr.people
                        if p.actor_id == a.actor_id])
        if len(pts):
            ax.plot(pts[:, 0], pts[:, 1], "-o", color=np.array(COLOURS[a.actor_id % 5]) / 255, lw=2, ms=3,
                    label=f"{a.name} (truth{', seated' if a.seated else ''})")
    if estimated is not None and len(estimated.registered()) >= 3:
        sim, _ = align_cameras(estimated, truth.cameras)
        for f in estimated.registered():
            c2w = sim.apply_c2w(f.c2w())
            ax.arrow(*c2w[:2, 3], *(0.4 * c2w[:2, 2]), color="tab:red", head_width=0.08, alpha=0.6)
        if humans is not None:
            for fh in humans.frames:
                for p in fh.people:
                    pel = sim.apply(np.asarray(p.joints_world)[HIPS].mean(0, keepdims=True))[0]
                    ax.plot(pel[0], pel[1], "x", color=np.array(COLOURS[p.track_id % 5]) / 255, ms=4)
    ax.set_aspect("equal")
    ax.set_title("top-down: true cameras (black), estimated (red); true pelvis paths (lines), fits (x, by track)",
                 fontsize=8)
    ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _draw_skeleton(img: np.ndarray, xy: np.ndarray, colour: tuple[int, int, int], thickness: int) -> None:
    """The bones between joints `xy` [J, 2] (pixels; NaN: not drawn); joints far off the image are not drawn."""
    shown = np.isfinite(xy).all(1) & (np.abs(np.nan_to_num(xy)) < 1e6).all(1)  # cv2.line takes int32 pixels
    for a, b in skeleton.BONES:
        if shown[a] and shown[b]:
            cv2.line(img, tuple(int(v) for v in xy[a]), tuple(int(v) for v in xy[b]), colour, thickness, cv2.LINE_AA)


def draw_fit(img: np.ndarray, joints_world: np.ndarray, K: np.ndarray, c2w: np.ndarray, colour: tuple[int, int, int],
             thickness: int = 2) -> None:
    """A fitted body's joints [J, 3] (world) projected with the camera (K, OpenCV camera-to-world) and drawn as
    bones; joints behind the camera are left out."""
    xy, z = project(K, c2w, joints_world)
    xy[z <= 0] = np.nan
    _draw_skeleton(img, xy, colour, thickness)


def shot_overlays(folder: Path, episode_dir: Path, truth: SyntheticTruth, estimated: CamerasFile | None,
                  humans: HumansFile | None) -> list[Path]:
    """The middle frame of each shot: true joints thin white, fitted joints (projected with the estimated
    camera) thick in the track's colour."""
    folder.mkdir(parents=True, exist_ok=True)
    cams = estimated.by_name() if estimated is not None else {}
    out = []
    for shot in truth.shots:
        frames = [f for f in truth.frames if f.shot == shot.shot]
        frame = frames[len(frames) // 2]
        img = cv2.imread(str(episode_dir / frame.image_name))
        if img is None:
            continue
        for p in frame.people:
            _draw_skeleton(img, np.asarray(p.joints_px), (255, 255, 255), 1)
        fh = humans.frame(frame.image_name) if humans is not None else None
        cam = cams.get(frame.image_name)
        if fh is not None and cam is not None and cam.registered and cam.camtoworld is not None:
            for p in fh.people:
                bgr = COLOURS[p.track_id % 5][::-1]
                draw_fit(img, np.asarray(p.joints_world), cam.K(), cam.c2w(), bgr)
                cv2.putText(img, f"track {p.track_id}", (int(p.box.x0), max(int(p.box.y0) - 4, 10)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, bgr, 1, cv2.LINE_AA)
        cv2.putText(img, f"{shot.shot} ({shot.rig})", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1,
                    cv2.LINE_AA)
        path = folder / f"{shot.shot}.png"
        cv2.imwrite(str(path), img)
        out.append(path)
    return out


def nerf_beside_truth(path: Path, renders: Path, episode_dir: Path, truth: SyntheticTruth) -> Path | None:
    rows = []
    for frame in truth.frames:
        rgb = renders / f"{Path(frame.image_name).stem}_rgb.png"
        if not rgb.exists():
            continue
        nerf = cv2.imread(str(rgb))
        true = cv2.resize(cv2.imread(str(episode_dir / frame.image_name)), (nerf.shape[1], nerf.shape[0]),
                          interpolation=cv2.INTER_AREA)
        rows.append(np.concatenate([true, nerf], 1))
    if not rows:
        return None
    width = max(r.shape[1] for r in rows)
    rows = [cv2.resize(r, (width, int(r.shape[0] * width / r.shape[1]))) for r in rows]
    cv2.imwrite(str(path), np.concatenate(rows, 0))
    return path


def draw_pictures(out: Path, truth: SyntheticTruth, score=None) -> list[Path]:
    """Every picture the result allows, under OUT/pictures."""
    pictures = Path(out) / "pictures"
    pictures.mkdir(parents=True, exist_ok=True)
    result = Path(out) / "result"
    estimated = _load(CamerasFile, result / "cameras.json")
    humans = _load(HumansFile, result / "humans" / "humans.json")
    made = [topdown(pictures / "topdown.png", truth, estimated, humans)]
    made += shot_overlays(pictures / "shots", Path(out) / "episode", truth, estimated, humans)
    nerf = nerf_beside_truth(pictures / "nerf_vs_truth.png", result / "nerf" / "renders", Path(out) / "episode", truth)
    return made + ([nerf] if nerf else [])
