"""A third-party model failing on one frame (MediaPipe's XNNPack "failed to reshape runtime" took the SfM stage
down) is restarted and tried again; failing twice is a warning for that frame, and the stage goes on."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.ingest import run as ingest_run
from services.ingest.config import IngestConfig
from services.persons.recovery import FreshOnFailure, ModelFailure
from shared.errors import Cancelled, InputError
from shared.stage_context import SilentContext
from tests.ingest.test_ingest import write_image


class FlakyModel:
    """Fails on the inputs named in `bad` (a shared dict: how many more times each one fails)."""

    def __init__(self, bad: dict) -> None:
        self.bad, self.closed = bad, False

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        key = int(rgb[0, 0, 0])
        if self.bad.get(key, 0) > 0:
            self.bad[key] -= 1
            raise RuntimeError("failed to reshape runtime")
        return np.full(rgb.shape[:2], 255, np.uint8)

    def close(self) -> None:
        self.closed = True


def test_a_call_failing_once_is_retried_on_a_fresh_instance():
    bad = {7: 1}
    built: list[FlakyModel] = []
    slot = FreshOnFailure(lambda: built.append(FlakyModel(bad)) or built[-1])
    notes: list[str] = []
    out = slot.call(lambda m: m.mask(np.full((4, 4, 3), 7, np.uint8)), on_retry=notes.append)
    assert out.shape == (4, 4) and slot.retries == 1
    assert len(built) == 2 and built[0].closed and not built[1].closed
    assert notes == ["RuntimeError: failed to reshape runtime"]


def test_a_call_failing_twice_is_a_model_failure_and_an_input_error_is_not_retried():
    slot = FreshOnFailure(lambda: FlakyModel({7: 5}))
    with pytest.raises(ModelFailure, match="again on a fresh instance"):
        slot.call(lambda m: m.mask(np.full((4, 4, 3), 7, np.uint8)))

    def bad_input(_model):
        raise InputError("not an image")

    fresh = FreshOnFailure(lambda: FlakyModel({}))
    with pytest.raises(InputError):
        fresh.call(bad_input)
    assert fresh.retries == 0


def test_ingest_masks_every_frame_when_the_masker_fails_once_and_warns_where_it_fails_twice(tmp_path: Path,
                                                                                       monkeypatch):
    folder = tmp_path / "ep"
    folder.mkdir()
    for name, grey in (("a.jpg", 40), ("b.jpg", 120), ("c.jpg", 200)):
        write_image(folder / name, colour=(grey, grey, grey), size=(64, 48))
    # a frame is named by its top-left grey as read back (JPEG moves it a little)
    grey = {name: int(cv2.imread(str(folder / name))[0, 0, 0]) for name in ("a.jpg", "b.jpg", "c.jpg")}
    bad = {grey["b.jpg"]: 1, grey["c.jpg"]: 2}  # b fails once: retried, masked; c fails twice: a warning, no mask
    monkeypatch.setattr(ingest_run, "build_masker", lambda name, config, keypoints=None: FlakyModel(bad))
    ctx = SilentContext()
    index = ingest_run.ingest_episode(folder, IngestConfig(masker="boxes"), tmp_path / "frames", tmp_path / "masks", ctx)

    masks = {f.image_name: f.mask_name for f in index.frames}
    assert masks["a.jpg"] is not None and masks["b.jpg"] is not None and masks["c.jpg"] is None
    assert any("b.jpg" in w and "retried on a fresh instance" in w for w in ctx.warnings), ctx.warnings
    assert any("c.jpg" in w and "failed twice" in w and "no person mask" in w for w in ctx.warnings), ctx.warnings


def test_the_humans_stage_keypoints_go_on_when_the_keypoint_model_fails(tmp_path: Path, monkeypatch):
    from services.humans import inputs
    from services.humans.keypoints.config import KeypointsConfig
    from shared.contracts import artifacts as keys
    from shared.contracts.cameras import CameraFrame
    from shared.contracts.keypoints import KeypointFrame
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path / "store")
    frames = []
    for name, grey in (("a.png", 40), ("b.png", 120), ("c.png", 200)):
        ok, png = cv2.imencode(".png", np.full((24, 32, 3), grey, np.uint8))
        store.put_bytes(keys.FRAMES_PREFIX + name, png.tobytes())
        frames.append(CameraFrame(image_name=name, width=32, height=24, shot="s0"))
    bad = {120: 1, 200: 2}

    class FlakyDetector:
        def __init__(self, conf, timing) -> None:
            self.timing = timing

        def new_sequence(self) -> None:
            pass

        def detect_alone(self, rgb: np.ndarray, image_name: str) -> tuple[KeypointFrame, list]:
            FlakyModel(bad).mask(rgb)
            return KeypointFrame(image=image_name), []

        def close(self) -> None:
            pass

    monkeypatch.setattr(inputs, "KeypointDetector", FlakyDetector)
    ctx = SilentContext()
    found, _ = inputs.episode_keypoints(KeypointsConfig(), None, store, frames, None, ctx)
    assert sorted(found) == ["a.png", "b.png", "c.png"]
    assert any("b.png" in w and "retried on a fresh instance" in w for w in ctx.warnings), ctx.warnings
    assert any("c.png" in w and "failed twice" in w and "no people there" in w for w in ctx.warnings), ctx.warnings
    assert not any("a.png" in w for w in ctx.warnings), ctx.warnings  # the frame the model does not fail on


def in_a_thread_flushing_denormals(fn):
    """Run `fn` in a fresh thread with torch.set_flush_denormal(True), as NeRF training and bench/nerf/fox.py set
    it (the CPU's FTZ/DAZ flags are per thread: the test's own thread is left as it was). Returns what fn gave."""
    import threading

    torch = pytest.importorskip("torch")
    out: dict = {}

    def run() -> None:
        assert torch.set_flush_denormal(True), "this CPU cannot flush denormals"
        try:
            out["value"] = fn()
        except Exception as exc:  # noqa: BLE001 - handed back to the test
            out["error"] = exc
        finally:
            torch.set_flush_denormal(False)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join(timeout=120)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_the_person_segmenter_runs_in_a_thread_that_flushes_denormals():
    """The cause of MediaPipe's XNNPack "failed to reshape runtime" (bench/nerf/fox.py --own-sfm): a selfie
    segmentation graph built while torch's flush-denormal flag is on fails on every call, on a fresh instance as
    well (reproduced here without denormals_kept). It is built with denormals kept, and then runs; the flag is
    left as the caller had it."""
    from services.persons.detector import PersonBox
    from services.persons.recovery import flushing_denormals
    from services.persons.segmentation import PersonSegmenter

    rgb = np.zeros((240, 320, 3), np.uint8)
    cv2.ellipse(rgb, (160, 120), (40, 100), 0, 0, 360, (200, 170, 150), -1)
    box = PersonBox(x0=100, y0=10, x1=220, y1=230, score=0.9)

    def segment() -> tuple[bool, list]:
        with PersonSegmenter() as segmenter:
            segments = segmenter.segment(rgb, [box])
            return flushing_denormals(), segments

    still_flushing, segments = in_a_thread_flushing_denormals(segment)
    assert still_flushing and len(segments) == 1
    x0, y0, x1, y1 = segments[0].window
    assert segments[0].soft.shape == (y1 - y0, x1 - x0)
    assert not flushing_denormals()
    with PersonSegmenter() as segmenter:  # the same image in this thread: the same mask
        np.testing.assert_allclose(segments[0].soft, segmenter.segment(rgb, [box])[0].soft, atol=1e-6)



class SlowFlakyModel(FlakyModel):
    """A FlakyModel that takes its time over the inputs in `slow`: a later frame on another thread finishes first."""

    def __init__(self, bad: dict, slow: set) -> None:
        super().__init__(bad)
        self.slow = slow

    def mask(self, rgb: np.ndarray) -> np.ndarray:
        if int(rgb[0, 0, 0]) in self.slow:
            time.sleep(0.3)
        return super().mask(rgb)


def test_ingest_on_two_maskers_gives_the_one_masker_index_and_warnings_in_frame_order(tmp_path: Path, monkeypatch):
    folder = tmp_path / "ep"
    folder.mkdir()
    greys = (30, 60, 90, 120, 150, 180, 210, 240)
    for k, grey in enumerate(greys):
        write_image(folder / f"f{k}.jpg", colour=(grey, grey, grey), size=(64, 48))
    read = [int(cv2.imread(str(folder / f"f{k}.jpg"))[0, 0, 0]) for k in range(len(greys))]
    built: list[FlakyModel] = []

    def build(name, config, keypoints=None):
        built.append(SlowFlakyModel(bad, {read[1]}))
        return built[-1]

    monkeypatch.setattr(ingest_run, "build_masker", build)
    runs = []
    for workers, failing in ((1, (1, 2, 6)), (2, (1, 2, 6)), (2, ())):
        bad = {read[k]: 2 for k in failing}  # these frames fail twice: a warning each, no mask
        built.clear()
        ctx = SilentContext()
        conf = IngestConfig(masker="boxes", keypoints={"workers": workers})
        index = ingest_run.ingest_episode(folder, conf, tmp_path / "frames", tmp_path / "masks", ctx)
        assert all(m.closed for m in built)
        runs.append((index.model_dump(), ctx.warnings, len(built)))
    (one, one_warnings, _), (two, two_warnings, _), (_, _, maskers) = runs
    assert maskers == 2  # no failures: one masker per thread
    failed = [w.split(":")[0] for w in one_warnings if "failed twice" in w]
    assert failed == ["frame f1.jpg", "frame f2.jpg", "frame f6.jpg"]
    assert two == one and two_warnings == one_warnings


class CancelledAfter(SilentContext):
    """Cancelled once the progress has told `message`."""

    def __init__(self, message: str) -> None:
        super().__init__()
        self.message = message

    def cancelled(self) -> bool:
        return any(message == self.message for _, message in self.events)


def _grey_episode(folder: Path, count: int) -> None:
    folder.mkdir()
    for k in range(count):
        write_image(folder / f"f{k}.jpg", colour=(20 * k + 30,) * 3, size=(64, 48))


def test_ingest_cancelled_on_two_maskers_stops_closes_them_and_writes_no_later_mask(tmp_path: Path, monkeypatch):
    _grey_episode(tmp_path / "ep", 8)
    built: list[FlakyModel] = []

    def build(name, config, keypoints=None):
        built.append(SlowFlakyModel({}, set()))
        return built[-1]

    monkeypatch.setattr(ingest_run, "build_masker", build)
    conf = IngestConfig(masker="boxes", keypoints={"workers": 2})
    with pytest.raises(Cancelled):
        ingest_run.ingest_episode(tmp_path / "ep", conf, tmp_path / "frames", tmp_path / "masks",
                                  CancelledAfter("masked f2.jpg"))
    assert len(built) == 2 and all(m.closed for m in built)
    written = sorted(p.name for p in (tmp_path / "masks").rglob("*.png"))
    assert written == ["f0.jpg.png", "f1.jpg.png", "f2.jpg.png"]  # each one whole: written in the stage's thread
    assert all(cv2.imread(str(tmp_path / "masks" / name), cv2.IMREAD_GRAYSCALE).min() == 255 for name in written)


def test_ingest_maskers_default_to_at_most_two_on_many_cores(tmp_path: Path, monkeypatch):
    _grey_episode(tmp_path / "ep", 8)
    built: list[FlakyModel] = []

    def build(name, config, keypoints=None):
        built.append(FlakyModel({}))
        return built[-1]

    monkeypatch.setattr(ingest_run, "build_masker", build)
    monkeypatch.setattr(ingest_run, "usable_cores", lambda: 16)
    for workers, maskers in ((None, 2), (3, 3)):
        built.clear()
        ingest_run.ingest_episode(tmp_path / "ep", IngestConfig(masker="boxes", keypoints={"workers": workers}),
                                  tmp_path / f"frames{workers}", tmp_path / f"masks{workers}", SilentContext())
        assert len(built) == maskers
