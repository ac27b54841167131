"""The multi-person 2D front end (KeypointDetector) on real frames: crops that fail at one scale,
left/right swaps against the track, a person cut by the border (against its OpenPose reference), and bad
input (no people, 30 people, a black frame, a mirror image). Skipped where the data sets are absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.humans import skeleton
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.io import parse_openpose
from shared.errors import InputError
from tests.humans.humans_synth import POSE2SIM_TRIAL

pytest.importorskip("mediapipe")
cv2 = pytest.importorskip("cv2")

PANOPTIC = Path(__file__).resolve().parents[3] / "shared/data/panoptic_5view/tests/data/panoptic_body3d/demo"


def _video_frames(cam: int, wanted: list[int]) -> dict[int, np.ndarray]:
    video = POSE2SIM_TRIAL / "videos" / f"cam{cam:02d}.mp4"
    if not video.is_file():
        pytest.skip(f"pose2sim_lab data absent ({video})")
    cap, out = cv2.VideoCapture(str(video)), {}
    for f in range(max(wanted) + 1):
        ok, bgr = cap.read()
        assert ok
        if f in wanted:
            out[f] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return out


def _reference(cam: int, f: int):
    ref = parse_openpose(POSE2SIM_TRIAL / "pose" / f"cam{cam:02d}_json" / f"cam{cam:02d}.{f:04d}.json").people
    return max(ref, key=lambda p: p.box.height)


def _errors(p, ref) -> tuple[float, float]:
    """Median body-joint distance to the reference, as labelled and mirrored."""
    seen = (p.conf() > 0) & (ref.conf() > 0.3)
    seen[:5] = False
    flip = np.array(skeleton.FLIP)
    as_is = np.linalg.norm(p.xy()[seen] - ref.xy()[seen], axis=-1)
    mirrored = np.linalg.norm(p.xy()[flip][seen] - ref.xy()[seen], axis=-1)
    return float(np.median(as_is)), float(np.median(mirrored))


def _detector(**update):
    from services.humans.keypoints.sources import KeypointDetector

    return KeypointDetector(KeypointsConfig.model_validate({"detector": {"num_threads": 1}, **update}))


def _main(frame, ref):
    return min(frame.people, key=lambda p: _errors(p, ref)[0], default=None)


def test_boxes_that_fail_at_the_first_crop_still_give_the_person():
    """pose2sim cam03: frames 45 and 50 gave "found no person in the box" and frames 30 and 40 a box on
    the legs only before the masked crops, the wider crop and the re-crop to the landmarks' extent."""
    frames = _video_frames(3, [30, 40, 45, 50])
    with _detector() as kd:
        for f, rgb in frames.items():
            kd.new_sequence()
            ref = _reference(3, f)
            p = _main(kd.detect(rgb, f"cam03/{f}"), ref)
            assert p is not None, f"frame {f}: no person"
            assert _errors(p, ref)[0] < 0.05 * ref.box.height, f"frame {f}: keypoints off the body"


def test_left_right_swaps_are_fixed_against_the_track():
    """pose2sim cam02 frames 30-40: BlazePose labels the body mirrored in some of them (the person faces
    the camera throughout). With the track check no kept detection is swapped; without it some are."""
    frames = _video_frames(2, list(range(30, 41)))

    def swapped(**update) -> tuple[int, int]:
        with _detector(**update) as kd:
            n = bad = 0
            for f, rgb in frames.items():
                p = _main(kd.detect(rgb, f"cam02/{f}"), _reference(2, f))
                if p is not None:
                    as_is, mirrored = _errors(p, _reference(2, f))
                    n, bad = n + 1, bad + int(mirrored < as_is)
            return bad, n

    bad, n = swapped()
    assert n >= 9 and bad == 0
    bad_off, _ = swapped(laterality={"track": False, "facing": False})
    assert bad_off >= 2  # the check has something to fix on these frames


@pytest.fixture(scope="module")
def panoptic_rgb() -> np.ndarray:
    path = PANOPTIC / "00_12" / "00_12_00004500.jpg"
    if not path.is_file():
        pytest.skip(f"panoptic_5view data absent ({path})")
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def cam01_frame0():
    return _video_frames(1, [0])[0], _reference(1, 0)


# Where pose2sim cam01 frame 0 is cut through the person: (first row, last row, first column) as fractions of
# the reference box (None: the image edge).
CUTS = {
    "at the hips": (None, 0.55, None),
    "through the body's left side": (None, None, 0.4),
    "below the shoulders": pytest.param(
        (0.3, None, None), marks=pytest.mark.xfail(strict=True, reason=(
            "known failure: the border pass finds the body (test below) but labels it mirrored (99 px off as "
            "labelled, 24 mirrored): with the head cut off a front view and a back view look alike to BlazePose, "
            "and one frame has no track for the left/right check"))),
}


@pytest.mark.parametrize("cut", CUTS.values(), ids=list(CUTS))
def test_a_person_cut_by_the_image_border_is_found_on_the_part_left(cam01_frame0, cut):
    """The person is still found, with the keypoints left in the frame on the OpenPose reference."""
    rgb, ref = cam01_frame0
    b = ref.box
    top = 0 if cut[0] is None else int(b.y0 + cut[0] * b.height)
    bottom = rgb.shape[0] if cut[1] is None else int(b.y0 + cut[1] * b.height)
    left = 0 if cut[2] is None else int(b.x0 + cut[2] * b.width)
    frame_part = np.ascontiguousarray(rgb[top:bottom, left:])
    h, w = frame_part.shape[:2]
    xy = ref.xy() - [left, top]
    inside = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    shifted = ref.model_copy(update={"joints": xy.tolist(), "confidence": np.where(inside, ref.conf(), 0.0).tolist()})
    with _detector() as kd:
        frame = kd.detect(frame_part, "cut")
    p = _main(frame, shifted)
    assert p is not None, f"nobody found ({[s.reason for s in frame.skipped]})"
    seen = (p.conf() > 0) & (shifted.conf() > 0.3)
    seen[:5] = False
    assert seen.sum() >= 4, "too few body joints on the reference"
    assert _errors(p, shifted)[0] < 0.05 * b.height, "keypoints off the body"


def test_a_person_cut_below_the_shoulders_by_the_top_border_is_found_on_the_body(cam01_frame0):
    """The crop of the part left gets a whole body fitted into it (the face on the belly), which the person-mask
    check refuses; the border pass (the landmark model alone on a window padded past the top border) finds the body,
    its joints on the reference's in one labelling or the other (see "below the shoulders" above)."""
    rgb, ref = cam01_frame0
    top = int(ref.box.y0 + 0.3 * ref.box.height)
    xy = ref.xy() - [0, top]
    shifted = ref.model_copy(update={"joints": xy.tolist(), "confidence": np.where(xy[:, 1] >= 0, ref.conf(), 0.0).tolist()})
    with _detector() as kd:
        frame = kd.detect(np.ascontiguousarray(rgb[top:]), "cut")
        assert kd.timing.border_people == 1
    p = _main(frame, shifted)
    assert p is not None, f"nobody found ({[s.reason for s in frame.skipped]})"
    assert p.conf()[:5].max() == 0  # no face where the frame has none
    assert min(_errors(p, shifted)) < 0.05 * ref.box.height


def test_bad_frames_give_no_people_or_a_reason_per_skipped_detection(panoptic_rgb):
    h, w = panoptic_rgb.shape[:2]
    with _detector() as kd:
        black = kd.detect(np.zeros((h, w, 3), np.uint8), "black")
        assert black.people == [] and all(s.reason for s in black.skipped)
        # A frame with no people: the empty part of the dome above the people, stretched to the frame size.
        empty = cv2.resize(np.ascontiguousarray(panoptic_rgb[: h // 6]), (w, h))
        found = kd.detect(empty, "empty")
        assert found.people == [] and all(s.reason for s in found.skipped)
        # 30 people: ten copies of a three-person view composed into one image.
        tile = cv2.resize(panoptic_rgb, (w // 5, h // 2))
        crowd = np.ascontiguousarray(np.vstack([np.hstack([tile] * 5)] * 2))
        frame = kd.detect(crowd, "crowd")
        # People ~100 px tall at 1920x1080: most are too small for the 300x300 detector and BlazePose
        # (4 of 30 found when written); every skipped box says why.
        assert frame.people and all(s.reason for s in frame.skipped)
        with pytest.raises(InputError):
            kd.detect(np.zeros((h, w), np.uint8), "grey")
        with pytest.raises(InputError):
            kd.detect(np.zeros((1, 1, 3), np.uint8), "tiny")


def test_a_mirror_image_gives_the_mirrored_labelling():
    """The frame flipped left-right shows a person whose left is the original's right: mapped back (x
    mirrored, FLIP relabelled) the keypoints lie on the original detection's."""
    rgb = _video_frames(1, [0])[0]
    w = rgb.shape[1]
    with _detector() as kd:
        ref = _reference(1, 0)
        p = _main(kd.detect(rgb, "frame"), ref)
        kd.new_sequence()
        mirror = kd.detect(np.ascontiguousarray(rgb[:, ::-1]), "mirror")
    assert p is not None and mirror.people
    flip = np.array(skeleton.FLIP)

    def back(q):
        xy = q.xy()[flip]
        xy[:, 0] = w - 1 - xy[:, 0]
        return xy, q.conf()[flip]

    errs = []
    for q in mirror.people:
        xy, conf = back(q)
        seen = (conf > 0) & (p.conf() > 0)
        errs.append(float(np.median(np.linalg.norm(xy[seen] - p.xy()[seen], axis=-1))))
    assert min(errs) < 0.05 * ref.box.height
