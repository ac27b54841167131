"""The generated sitcom episode: settings refused before rendering; a tiny episode whose truth is consistent
with its own pixels (joints project where stored, the person mask covers them, the set lies behind them)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.contracts.frames import EpisodeManifest
from shared.contracts.synthetic_truth import GAZE_TARGET_DEG, SyntheticTruth
from shared.errors import InputError
from shared.synthetic.render import PinholeCamera
from shared.synthetic.sitcom import SitcomEpisode, generate_sitcom_episode, load_truth, sitcom_config
from shared.synthetic.sitcom.generate import video_repeat

from tests.synthetic.conftest import TINY


@pytest.mark.parametrize("values, key", [
    ({"n_actors": 7}, "n_actors"),
    ({"n_cameras": 1}, "n_cameras"),
    ({"shot_seconds": (3.0, 1.0)}, "shot_seconds"),
    ({"actor_height_m": (1.2, 1.9)}, "actor_height_m"),
    ({"fps": 0.5, "shot_seconds": (1.0, 2.0)}, "shot_seconds"),
    ({"zoom": 2.0}, "zoom"),
    ({"widht": 640}, "widht"),
])
def test_bad_settings_are_refused_naming_the_key(values: dict, key: str, tmp_path: Path) -> None:
    with pytest.raises(InputError, match=key):
        generate_sitcom_episode(tmp_path / "ep", sitcom_config(values))
    assert not (tmp_path / "ep").exists()  # refused before anything was rendered


def _truth_dir(episode: SitcomEpisode) -> Path:
    return episode.truth_path.parent


def test_layout_truth_schema_and_video(episode: SitcomEpisode) -> None:
    truth = load_truth(episode.truth_path)
    assert json.loads(episode.truth_path.read_text())["schema"] == "sitcoms3d.synthetic_truth/v1"
    manifest = EpisodeManifest.model_validate_json((episode.episode_dir / "episode.json").read_text())
    names = [f.image for f in manifest.frames]
    assert names == [f.image_name for f in truth.frames] == [f.image_name for f in truth.cameras.frames]
    assert all((episode.episode_dir / n).exists() for n in names)
    assert not (episode.episode_dir / "truth").exists() and not any(episode.episode_dir.glob("*.mp4"))
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(episode.video))
    meta = next(reader)
    assert meta["codec"] == "h264" and tuple(meta["size"]) == (TINY["width"], TINY["height"])
    assert sum(1 for _ in reader) == len(names) * video_repeat(TINY["fps"])
    assert meta["fps"] == pytest.approx(TINY["fps"] * video_repeat(TINY["fps"]))
    # shots are cut between recurring rigs; every shot change is two consecutive frames of different shots
    assert len(truth.shot_changes) == TINY["n_shots"] - 1
    index = {f.image_name: f.index for f in truth.frames}
    for change in truth.shot_changes:
        assert index[change.frame_b] == index[change.frame_a] + 1 and change.shot_a != change.shot_b
    assert {s.rig for s in truth.shots} <= {"master", "left"}
    lo, hi = TINY.get("actor_height_m", (1.55, 1.95))
    assert all(lo - 0.03 <= a.height_m <= hi + 0.03 for a in truth.actors)
    assert len({round(a.height_m, 3) for a in truth.actors}) == len(truth.actors)


def test_joints_project_to_the_stored_pixels(episode: SitcomEpisode) -> None:
    truth = episode.truth
    seen = 0
    for frame, cam in zip(truth.frames, truth.cameras.frames):
        camera = PinholeCamera.from_frame(cam)
        for person in frame.people:
            uv, z = camera.project(np.asarray(person.joints_world))
            np.testing.assert_allclose(uv, person.joints_px, atol=1e-6)
            np.testing.assert_allclose(z, person.joints_depth, atol=1e-6)
            seen += sum(person.joint_visible)
    assert seen > 0


def test_mask_covers_visible_joints_and_set_is_behind_them(episode: SitcomEpisode) -> None:
    truth, folder = episode.truth, _truth_dir(episode)
    covered = total = 0
    for frame in truth.frames:
        labels = cv2.imread(str(folder / frame.labels), cv2.IMREAD_UNCHANGED)
        set_depth = np.load(folder / frame.set_depth)
        assert labels.shape == set_depth.shape == (TINY["height"], TINY["width"])
        for person in frame.people:
            mask = labels == person.actor_id + 1
            assert person.visible_pixels == int(mask.sum())
            for (u, v), z, vis in zip(person.joints_px, person.joints_depth, person.joint_visible):
                if not vis:
                    continue
                r, c = int(v), int(u)
                total += 1
                covered += bool(mask[max(r - 1, 0): r + 2, max(c - 1, 0): c + 2].any())
                assert set_depth[r, c] > z - 0.02  # the set alone lies behind a visible joint
            if person.box is not None:
                ys, xs = np.nonzero(mask)
                assert (person.box.x0, person.box.y1) == (xs.min(), ys.max() + 1)
    assert total > 20 and covered / total >= 0.95


def test_gaze_and_body_truth(episode: SitcomEpisode) -> None:
    truth = episode.truth
    heads = {}
    for frame in truth.frames:
        heads = {p.name: np.asarray(p.head) for p in frame.people}
        for person in frame.people:
            gaze = np.asarray(person.gaze)
            assert abs(np.linalg.norm(gaze) - 1) < 1e-6
            if person.gaze_target.kind == "person" and person.gaze_target.name in heads:
                d = heads[person.gaze_target.name] - np.asarray(person.head)
                angle = np.degrees(np.arccos(d @ gaze / np.linalg.norm(d)))
                assert angle <= GAZE_TARGET_DEG + 2.0  # targets are aimed at heads a moment before
            assert len(person.body.pose) == len(truth.pose_bones)
            assert all(0.0 <= s <= 1.0 for s in person.body.phenotype)
    assert SyntheticTruth.model_validate_json(episode.truth_path.read_text()).frames[0].people


def test_the_video_is_an_episode_the_ingest_cuts_where_the_truth_does(episode: SitcomEpisode, tmp_path: Path) -> None:
    from services.pipeline.embedded import run_embedded
    from shared.contracts.frames import FrameIndex

    run_embedded(episode.video.parent, tmp_path / "out", ["ingest"], progress=False)
    index = FrameIndex.model_validate_json((tmp_path / "out" / "frames.json").read_text())
    shots: dict[str, list[float]] = {}
    for f in index.frames:
        shots.setdefault(f.shot, []).append(f.time_s)
    truth = episode.truth
    assert len(shots) == len(truth.shots)
    # each detected shot starts where a true shot starts (to a video frame)
    starts = sorted(min(t) for t in shots.values())
    true_starts = [truth.frame(s.first_frame).time_s for s in truth.shots]
    np.testing.assert_allclose(starts, true_starts, atol=1.5 / (TINY["fps"] * video_repeat(TINY["fps"])))


def test_the_same_seed_renders_the_same_episode(episode: SitcomEpisode, tmp_path: Path) -> None:
    """Generation is a function of the settings: the speed-ups (one torch thread, rays only inside each person's
    screen rectangle) must not make it depend on anything else."""
    again = generate_sitcom_episode(tmp_path / "again", sitcom_config({**TINY, "write_video": False}))
    assert json.loads(again.truth.to_json())["frames"] == json.loads(episode.truth.to_json())["frames"]
    for frame in episode.truth.frames:
        for folder, name in ((episode.episode_dir, frame.image_name), (_truth_dir(episode), frame.labels)):
            other = again.episode_dir if folder == episode.episode_dir else _truth_dir(again)
            assert (folder / name).read_bytes() == (other / name).read_bytes(), name
    assert set(again.timings) >= {"pose_actors", "render_set", "render_people"}
