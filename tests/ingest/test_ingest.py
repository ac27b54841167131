"""Ingest of episode folders: scanning, shot cuts, frame sampling, masks, and the errors users meet."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError
from tests.conftest import shared_data

from services.ingest.config import IngestConfig
from services.ingest.frames import plan_frames, video_shot_frames
from services.ingest.run import ingest_episode
from services.ingest.scan import MediaKind, scan_episode
from services.ingest.shots import Shot, detect_video_shots, image_shots, video_stems
from services.persons.detector import DetectorConfig
from shared.contracts.frames import FrameIndex, FrameRecord, FrameRole
from shared.errors import Cancelled, ErrorCode, InputError, Sitcoms3dError
from shared.stage_context import SilentContext

cv2.setNumThreads(1)

FPS = 10.0
SCENE_LENGTHS = (40, 30, 50)  # frames; cuts at 40 and 70, 120 frames in all
SCENE_COLOURS = ((220, 60, 60), (60, 220, 60), (60, 60, 220))  # BGR: blue-ish, green-ish, red-ish


def write_video(path: Path, lengths=SCENE_LENGTHS, fps: float = FPS, size=(160, 120)) -> Path:
    """Scenes of different colour and texture, each panning slowly, joined by hard cuts."""
    rng = np.random.default_rng(7)
    width, height = size
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert writer.isOpened()
    for scene, count in enumerate(lengths):
        colour = np.array(SCENE_COLOURS[scene % len(SCENE_COLOURS)], np.float32)
        texture = rng.random((height, width + 60, 1)).astype(np.float32)
        base = np.clip(colour * (0.6 + 0.4 * texture), 0, 255).astype(np.uint8)
        for i in range(count):
            writer.write(np.ascontiguousarray(base[:, i % 60 : i % 60 + width]))
    writer.release()
    return path


def write_image(path: Path, colour=(90, 120, 150), size=(64, 48)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.zeros((size[1], size[0], 3), np.uint8)
    image[:] = colour
    cv2.rectangle(image, (5, 5), (20, 30), (255, 255, 255), -1)
    assert cv2.imwrite(str(path), image)
    return path


def fast_config(**overrides) -> IngestConfig:
    return IngestConfig(masker="none", **overrides)


def dominant_channel(path: Path) -> int:
    return int(np.argmax(cv2.imread(str(path)).reshape(-1, 3).mean(axis=0)))


@pytest.fixture(scope="module")
def video_episode(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("video_episode")
    write_video(folder / "ep01.mp4")
    return folder


def run(folder: Path, config: IngestConfig, tmp_path: Path, ctx=None) -> tuple[FrameIndex, SilentContext]:
    ctx = ctx or SilentContext()
    index = ingest_episode(folder, config, tmp_path / "frames", tmp_path / "masks", ctx)
    return index, ctx


# ---- videos -----------------------------------------------------------------------------------


def test_hard_cuts_become_shots_at_the_right_frames(video_episode):
    scan = scan_episode(video_episode, fast_config())
    shots = detect_video_shots(scan.videos[0], fast_config())

    assert [(s.start_frame, s.end_frame) for s in shots] == [(0, 39), (40, 69), (70, 119)]
    assert [s.id for s in shots] == ["ep01:s000", "ep01:s001", "ep01:s002"]
    assert [(s.start_s, s.end_s) for s in shots] == [(0.0, 4.0), (4.0, 7.0), (7.0, 12.0)]


def test_adaptive_detector_and_threshold_are_configurable(video_episode):
    scan = scan_episode(video_episode, fast_config())
    # a threshold no colour change reaches: the whole video is one shot
    one = detect_video_shots(scan.videos[0], fast_config(shot_threshold=250.0))
    assert [(s.start_frame, s.end_frame) for s in one] == [(0, 119)]
    adaptive = detect_video_shots(scan.videos[0], fast_config(shot_detector="adaptive", shot_threshold=1.5))
    assert [s.start_frame for s in adaptive] == [0, 40, 70]


def test_video_frames_are_keyframes_at_cuts_and_samples_at_the_rate(video_episode, tmp_path):
    index, ctx = run(video_episode, fast_config(sample_fps=0.5), tmp_path)

    by_shot: dict[str, list] = {}
    for frame in index.frames:
        by_shot.setdefault(frame.shot, []).append(frame)
    assert list(by_shot) == ["ep01:s000", "ep01:s001", "ep01:s002"]
    keyframes = {s: [f.image_name for f in fs if f.role == FrameRole.KEYFRAME] for s, fs in by_shot.items()}
    samples = {s: [f.image_name for f in fs if f.role == FrameRole.SAMPLE] for s, fs in by_shot.items()}
    assert keyframes == {
        "ep01:s000": ["ep01/s000_000000.jpg", "ep01/s000_000039.jpg"],
        "ep01:s001": ["ep01/s001_000040.jpg", "ep01/s001_000069.jpg"],
        "ep01:s002": ["ep01/s002_000070.jpg", "ep01/s002_000119.jpg"],
    }
    # one frame every 2 s (20 frames) from each shot's start, strictly inside the shot
    assert samples == {
        "ep01:s000": ["ep01/s000_000020.jpg"],
        "ep01:s001": ["ep01/s001_000060.jpg"],
        "ep01:s002": ["ep01/s002_000090.jpg", "ep01/s002_000110.jpg"],
    }
    times = {f.image_name: f.time_s for f in index.frames}
    assert times["ep01/s001_000040.jpg"] == pytest.approx(4.0)
    assert times["ep01/s002_000119.jpg"] == pytest.approx(11.9)
    for frame in index.frames:
        assert frame.source == "ep01.mp4"
        assert (frame.width, frame.height) == (160, 120)
        assert frame.mask_name is None  # masker "none"
        assert cv2.imread(str(tmp_path / "frames" / frame.image_name)).shape == (120, 160, 3)
    # the frames on either side of a cut show the two different scenes
    frames = tmp_path / "frames"
    assert dominant_channel(frames / "ep01/s000_000039.jpg") == 0
    assert dominant_channel(frames / "ep01/s001_000040.jpg") == 1
    assert dominant_channel(frames / "ep01/s001_000069.jpg") == 1
    assert dominant_channel(frames / "ep01/s002_000070.jpg") == 2
    assert ctx.events[-1][0] == 1.0 and index.warnings == []


def test_one_frame_shot_gives_one_keyframe_and_rate_zero_gives_no_samples():
    single = Shot(id="v:s000", source="v.mp4", kind=MediaKind.VIDEO, index=0, start_frame=5, end_frame=5, fps=24.0)
    assert video_shot_frames(single, 0.5) == [(5, FrameRole.KEYFRAME)]
    long = Shot(id="v:s001", source="v.mp4", kind=MediaKind.VIDEO, index=1, start_frame=0, end_frame=239, fps=24.0)
    assert video_shot_frames(long, 0.0) == [(0, FrameRole.KEYFRAME), (239, FrameRole.KEYFRAME)]
    assert [i for i, _ in video_shot_frames(long, 0.5)] == [0, 48, 96, 144, 192, 239]


def test_large_video_frames_are_downscaled(tmp_path):
    folder = tmp_path / "ep"
    folder.mkdir()
    write_video(folder / "wide.mp4", lengths=(12,), size=(320, 180))
    index, _ = run(folder, fast_config(max_long_side=160), tmp_path / "out")
    assert {(f.width, f.height) for f in index.frames} == {(160, 90)}
    assert cv2.imread(str(tmp_path / "out" / "frames" / index.frames[0].image_name)).shape == (90, 160, 3)


def test_truncated_video_is_skipped_and_the_rest_goes_on(tmp_path):
    folder = tmp_path / "ep"
    folder.mkdir()
    data = write_video(tmp_path / "full.mp4").read_bytes()
    (folder / "broken.mp4").write_bytes(data[: len(data) // 2])
    write_image(folder / "still.jpg")
    index, ctx = run(folder, fast_config(), tmp_path / "out")
    assert [f.image_name for f in index.frames] == ["still.jpg"]
    assert any("broken.mp4" in w for w in index.warnings)
    assert index.warnings == ctx.warnings


def test_same_stem_videos_get_distinct_names(tmp_path):
    folder = tmp_path / "ep"
    folder.mkdir()
    write_video(folder / "take.mp4", lengths=(10,))
    write_video(folder / "take.avi", lengths=(10,))
    assert sorted(video_stems(scan_episode(folder, fast_config())).values()) == ["take_avi", "take_mp4"]


# ---- image folders and the manifest ------------------------------------------------------------


def test_images_without_manifest_are_one_shot_each_in_sorted_order(tmp_path):
    folder = tmp_path / "ep"
    for name in ("b.jpg", "a.png", "sub/c.jpeg"):
        write_image(folder / name)
    index, _ = run(folder, fast_config(), tmp_path / "out")
    assert [(f.image_name, f.shot, f.role) for f in index.frames] == [
        ("a.png", "a.png", FrameRole.KEYFRAME),
        ("b.jpg", "b.jpg", FrameRole.KEYFRAME),
        ("sub/c.jpeg", "sub/c.jpeg", FrameRole.KEYFRAME),
    ]
    # images are copied byte for byte
    assert (tmp_path / "out/frames/sub/c.jpeg").read_bytes() == (folder / "sub/c.jpeg").read_bytes()


def test_manifest_gives_shots_times_and_masks(tmp_path):
    folder = tmp_path / "ep"
    for name in ("f1.jpg", "f2.jpg", "f3.jpg", "f4.jpg", "extra.jpg"):
        write_image(folder / name)
    user_mask = np.zeros((48, 64), np.uint8)
    user_mask[10:20, 30:40] = 255
    (folder / "masks").mkdir()
    cv2.imwrite(str(folder / "masks/f4.png"), user_mask)
    manifest = {
        "frames": [
            {"image": "f1.jpg", "shot": "kitchen", "time_s": 1.0},
            {"image": "f2.jpg", "shot": "kitchen", "time_s": 1.5},
            {"image": "f3.jpg", "shot": "kitchen", "time_s": 2.0},
            {"image": "f4.jpg", "shot": "door", "time_s": 9.0, "mask": "masks/f4.png"},
            {"image": "gone.jpg", "shot": "door"},
        ]
    }
    (folder / "episode.json").write_text(json.dumps(manifest))

    index, _ = run(folder, fast_config(), tmp_path / "out")

    got = [(f.image_name, f.shot, f.role, f.time_s) for f in index.frames]
    assert got == [
        ("f1.jpg", "kitchen", FrameRole.KEYFRAME, 1.0),
        ("f2.jpg", "kitchen", FrameRole.SAMPLE, 1.5),
        ("f3.jpg", "kitchen", FrameRole.KEYFRAME, 2.0),
        ("f4.jpg", "door", FrameRole.KEYFRAME, 9.0),
        ("extra.jpg", "extra.jpg", FrameRole.KEYFRAME, None),  # not in the manifest: its own shot
    ]
    assert any("gone.jpg" in w and "does not exist" in w for w in index.warnings)
    # the user's mask is used as given; the mask file itself is not taken for a frame
    f4 = next(f for f in index.frames if f.image_name == "f4.jpg")
    assert f4.mask_name == "f4.jpg.png"
    assert np.array_equal(cv2.imread(str(tmp_path / "out/masks" / f4.mask_name), cv2.IMREAD_GRAYSCALE), user_mask)
    assert all(f.mask_name is None for f in index.frames if f.image_name != "f4.jpg")


def test_manifest_shots_keep_manifest_order_and_unlisted_images_follow(tmp_path):
    folder = tmp_path / "ep"
    for name in ("x.jpg", "y.jpg", "z.jpg"):
        write_image(folder / name)
    (folder / "episode.json").write_text(json.dumps({"frames": [{"image": "z.jpg", "shot": "A"}, {"image": "x.jpg", "shot": "A"}]}))
    shots = image_shots(scan_episode(folder, fast_config()))
    assert [(s.id, s.images) for s in shots] == [("A", ["z.jpg", "x.jpg"]), ("y.jpg", ["y.jpg"])]


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"frames": [{"shot": "a"}]}), "frames.0.image"),
        (json.dumps({"frames": "all of them"}), "frames"),
        (json.dumps({"frames": [{"image": "../outside.jpg"}]}), "relative path inside the episode folder"),
        (json.dumps({"frames": [{"image": "a.jpg"}, {"image": "a.jpg"}]}), "listed twice"),
        (json.dumps({"frames": [{"image": "b" * 300 + ".jpg"}]}), "frames.0.image"),
        (json.dumps({"frames": [{"image": "a.jpg", "mask": "m/" + "c" * 5000}]}), "frames.0.mask"),
        (json.dumps({"frames": [{"image": "a\u0000.jpg"}]}), "NUL byte"),
    ],
)
def test_malformed_manifest_is_an_input_error_saying_what_is_wrong(tmp_path, content, expected):
    write_image(tmp_path / "a.jpg")
    (tmp_path / "episode.json").write_text(content)
    with pytest.raises(InputError) as err:
        scan_episode(tmp_path, fast_config())
    assert err.value.code == ErrorCode.INVALID_INPUT
    assert "episode.json" in err.value.message and expected in err.value.message


def test_large_images_are_downscaled_not_copied(tmp_path):
    folder = tmp_path / "ep"
    write_image(folder / "big.png", size=(400, 200))
    index, _ = run(folder, fast_config(max_long_side=100), tmp_path / "out")
    assert (index.frames[0].width, index.frames[0].height) == (100, 50)
    assert cv2.imread(str(tmp_path / "out/frames/big.png")).shape == (50, 100, 3)


# ---- errors and warnings -----------------------------------------------------------------------


def expect_error(folder: Path, code: ErrorCode, config: IngestConfig | None = None) -> Sitcoms3dError:
    with pytest.raises(Sitcoms3dError) as err:
        scan_episode(folder, config or fast_config())
    assert err.value.code == code, err.value.message
    return err.value


def test_empty_folder(tmp_path):
    expect_error(tmp_path, ErrorCode.EMPTY_EPISODE)


def test_missing_folder(tmp_path):
    expect_error(tmp_path / "nope", ErrorCode.NOT_FOUND)


@pytest.mark.parametrize(("name", "expected"), [("d" * 300, "too long"), ("e\0f", "NUL byte")])
def test_a_folder_name_no_file_system_can_hold_is_an_input_error(tmp_path, name, expected):
    assert expected in expect_error(tmp_path / name, ErrorCode.INVALID_INPUT).message


def test_folder_with_only_text_files_names_them(tmp_path):
    (tmp_path / "readme.txt").write_text("hello")
    (tmp_path / "script.txt").write_text("lines")
    error = expect_error(tmp_path, ErrorCode.UNSUPPORTED_TYPE)
    assert "readme.txt" in error.message and "script.txt" in error.message


def test_corrupt_jpg_is_skipped_with_a_warning_and_the_others_go_on(tmp_path):
    folder = tmp_path / "ep"
    write_image(folder / "good1.jpg")
    write_image(folder / "good2.jpg")
    (folder / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg" * 10)
    # truncated after its header: only a full decode notices
    noise = np.random.default_rng(1).integers(0, 255, (150, 200, 3), dtype=np.uint8)
    data = cv2.imencode(".jpg", noise)[1].tobytes()
    (folder / "cut.jpg").write_bytes(data[: int(len(data) * 0.7)])
    (folder / "notes.txt").write_text("x")

    index, ctx = run(folder, fast_config(), tmp_path / "out")

    assert [f.image_name for f in index.frames] == ["good1.jpg", "good2.jpg"]
    assert any("bad.jpg" in w for w in index.warnings)
    assert any("cut.jpg" in w for w in index.warnings)
    assert any("notes.txt" in w and "unsupported" in w for w in index.warnings)
    assert ctx.warnings == index.warnings


def test_only_corrupt_media_is_no_readable_media(tmp_path):
    (tmp_path / "bad.jpg").write_bytes(b"garbage")
    (tmp_path / "bad.mp4").write_bytes(b"garbage" * 100)
    error = expect_error(tmp_path, ErrorCode.NO_READABLE_MEDIA)
    assert "bad.jpg" in error.message and "bad.mp4" in error.message


def test_oversize_files_are_skipped_and_all_oversize_is_file_too_large(tmp_path):
    small = write_image(tmp_path / "small.jpg", size=(8, 8))
    big = write_image(tmp_path / "big.jpg", size=(200, 200), colour=(0, 0, 0))
    assert small.stat().st_size < 1000 < big.stat().st_size
    scan = scan_episode(tmp_path, fast_config(max_image_bytes=1000))
    assert [m.name for m in scan.media] == ["small.jpg"]
    assert any("big.jpg" in w and "limit" in w for w in scan.warnings)

    error = expect_error(tmp_path, ErrorCode.FILE_TOO_LARGE, fast_config(max_image_bytes=10))
    assert "big.jpg" in error.message and "small.jpg" in error.message


def test_cancelled_job_stops(tmp_path, video_episode):
    class CancelledContext(SilentContext):
        def cancelled(self) -> bool:
            return True

    with pytest.raises(Cancelled):
        run(video_episode, fast_config(), tmp_path, CancelledContext())


def test_frame_name_clash_is_an_input_error(tmp_path):
    folder = tmp_path / "ep"
    folder.mkdir()
    write_video(folder / "clip.mp4", lengths=(10,))
    write_image(folder / "clip" / "s000_000000.jpg")
    scan = scan_episode(folder, fast_config())
    shots = detect_video_shots(scan.videos[0], fast_config()) + image_shots(scan)
    with pytest.raises(InputError, match="clip/s000_000000.jpg"):
        plan_frames(scan, shots, fast_config(), video_stems(scan))


def test_two_frames_with_one_release_name_are_refused_at_ingest_naming_both(tmp_path):
    """`a/b__c.jpg` and `a__b/c.jpg` are both `a__b__c.jpg` in the release's flat images/: refused before SfM."""
    folder = tmp_path / "ep"
    for name in ("a/b__c.jpg", "a__b/c.jpg"):
        write_image(folder / name)
    with pytest.raises(InputError, match=r"'a/b__c.jpg' and 'a__b/c.jpg' would both be 'a__b__c.jpg'"):
        run(folder, fast_config(), tmp_path / "out")


def test_the_sfm_stage_refuses_an_index_with_one_release_name_twice_before_any_work(tmp_path):
    """An index written by an earlier ingest (no such check then) fails at the SfM stage's start, not after it."""
    from services.sfm.config import SfmConfig
    from services.sfm.stage import main as sfm_main
    from shared.contracts import artifacts as keys
    from shared.stage_contract import StageRun
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path / "store")
    frames = [FrameRecord(image_name=n, source=n, width=64, height=48) for n in ("a/b__c.jpg", "a__b/c.jpg")]
    store.put_json(keys.FRAMES_INDEX, FrameIndex(frames=frames))  # no frame files: any work would fail otherwise
    with pytest.raises(InputError, match="would both be 'a__b__c.jpg'"):
        sfm_main(SfmConfig(), StageRun(store=store, ctx=SilentContext(), work_dir=tmp_path / "work"))


def test_a_frame_record_refuses_unknown_keys_and_a_stored_index_still_reads(tmp_path):
    record = {"image_name": "a.jpg", "source": "a.jpg", "width": 64, "height": 48}
    with pytest.raises(ValidationError, match=r"frames\.0\.widht\s+Extra inputs are not permitted"):
        FrameIndex.model_validate({"schema": "sitcoms3d.frames/v1", "frames": [{**record, "widht": 64}]})
    with pytest.raises(ValidationError, match=r"framez\s+Extra inputs are not permitted"):
        FrameIndex.model_validate({"frames": [record], "framez": []})
    # an index as an earlier ingest stored it (no mask_dilation_px, by alias) reads unchanged
    old = FrameIndex.model_validate_json(json.dumps({"schema": "sitcoms3d.frames/v1", "frames": [record],
                                                     "warnings": []}))
    assert old.frames[0].mask_dilation_px is None
    assert FrameIndex.model_validate_json(old.model_dump_json(by_alias=True)) == old


# ---- masks with the real masker ----------------------------------------------------------------


def test_segmentation_masks_are_written_for_frames_with_people(tmp_path):
    source = shared_data("panoptic_5view", "tests", "data", "panoptic_body3d", "demo", "00_23", "00_23_00006859.jpg")
    folder = tmp_path / "ep"
    folder.mkdir()
    shutil.copy(source, folder / "people.jpg")
    write_image(folder / "empty.jpg", size=(320, 240))
    config = IngestConfig(detector=DetectorConfig(cache_dir=tmp_path / "cache"), max_long_side=960)

    index, _ = run(folder, config, tmp_path / "out")

    masks = {f.image_name: cv2.imread(str(tmp_path / "out/masks" / f.mask_name), cv2.IMREAD_GRAYSCALE) for f in index.frames}
    people = masks["people.jpg"]
    assert people.shape == (540, 960)  # at the written (downscaled) frame size
    assert set(np.unique(people)) == {0, 255}
    assert 0.05 < (people > 0).mean() < 0.6
    assert not masks["empty.jpg"].any()


def test_folder_with_only_a_manifest_has_no_readable_media(tmp_path):
    (tmp_path / "episode.json").write_text(json.dumps({"frames": [{"image": "a.jpg"}]}))
    error = expect_error(tmp_path, ErrorCode.NO_READABLE_MEDIA)
    assert "episode.json" in error.message


def test_links_out_of_the_folder_are_not_read(tmp_path):
    outside = write_image(tmp_path / "elsewhere" / "secret.jpg")
    folder = tmp_path / "ep"
    write_image(folder / "inside.jpg")
    (folder / "link.jpg").symlink_to(outside)
    scan = scan_episode(folder, fast_config())
    assert [m.name for m in scan.media] == ["inside.jpg"]
    assert any("link.jpg" in w and "outside" in w for w in scan.warnings)


def test_the_ingest_stage_writes_frames_masks_and_index_to_the_store(tmp_path):
    """The stage as the registry runs it: the media folder in, frames/, masks/ and frames.json (last) in the store."""
    from services.pipeline.options import parse_options
    from services.pipeline.registry import run_stage
    from shared.contracts import artifacts as keys
    from shared.contracts.jobs import Stage
    from shared.errors import StageNotAvailable
    from shared.stage_contract import StageRun
    from shared.store.local import LocalStore

    folder = tmp_path / "ep"
    for name in ("a.jpg", "b.jpg"):
        write_image(folder / name)
    (folder / "masks").mkdir()
    cv2.imwrite(str(folder / "masks/b.png"), np.full((48, 64), 255, np.uint8))
    (folder / "episode.json").write_text(json.dumps({"frames": [
        {"image": "a.jpg", "shot": "s1"}, {"image": "b.jpg", "shot": "s1", "mask": "masks/b.png"}]}))
    store = LocalStore(tmp_path / "store")
    (tmp_path / "work").mkdir()
    run = StageRun(store=store, ctx=SilentContext(), work_dir=tmp_path / "work", episode_dir=folder)
    written = run_stage(Stage.INGEST, run, parse_options({"ingest": {"masker": "none"}}))
    assert written == sorted(["frames/a.jpg", "frames/b.jpg", "masks/b.jpg.png", keys.FRAMES_INDEX])
    index = store.get_model(keys.FRAMES_INDEX, FrameIndex)
    assert [(f.image_name, f.role, f.mask_name) for f in index.frames] == [
        ("a.jpg", FrameRole.KEYFRAME, None), ("b.jpg", FrameRole.KEYFRAME, "b.jpg.png")]
    with pytest.raises(StageNotAvailable, match="media folder"):
        run_stage(Stage.INGEST, StageRun(store=store, ctx=SilentContext(), work_dir=tmp_path / "work"),
                  parse_options(None))
