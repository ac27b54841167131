"""Left/right consistency of detected skeletons: a single-image pose model sometimes labels the person's
left side as the right (BlazePose does on a body seen from the front as if from the back, and on one
part of a body only).

Two checks, per body part (face, arms with the shoulders, legs with the hips and feet):
* against the track: the same person in the previous frame (the detection whose box overlaps most).
  A part whose mirrored labelling (`skeleton.FLIP`) lies clearly nearer the previous frame's joints
  than the labelling as detected is swapped back. A body turning round moves its joints smoothly, so
  it is not taken for a swap.
* against the body's facing: the face, shoulders and hips each say which way the body faces (the
  person's left side is on the image right when facing the camera). Shoulders and hips that disagree
  after the track check mean one of them is mislabelled and nothing tells which: the detection is
  dropped with a reason, never passed on as it is. A face that alone disagrees with the body (a small
  part, or a head turned) has its joints marked unseen.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import Field

from services.humans import skeleton
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from shared.stage_contract import StrictModel

# (left, right) joint pairs of each body part.
PARTS: dict[str, tuple[tuple[int, int], ...]] = {
    "face": ((1, 2), (3, 4)),
    "arms": ((5, 6), (7, 8), (9, 10)),
    "legs": ((11, 12), (13, 14), (15, 16), (17, 18), (19, 20), (21, 22)),
}
# The pair of each part whose image order tells the facing.
FACING_PAIRS: dict[str, tuple[int, int]] = {"face": (3, 4), "arms": (5, 6), "legs": (11, 12)}


class LateralityConfig(StrictModel):
    track: bool = True  # check each detection against the same person in the previous frame
    min_track_iou: float = Field(0.3, ge=0.0, le=1.0)  # box overlap for "the same person"
    # A part is swapped back when its mirrored labelling's mean joint distance to the previous frame
    # is below `flip_ratio` times the as-detected one, which must exceed `min_error` (fraction of the
    # person's size: below it left and right nearly coincide, as in a side view, and nothing is told).
    flip_ratio: float = Field(0.5, gt=0.0, le=1.0)
    min_error: float = Field(0.04, ge=0.0)
    facing: bool = True  # drop a detection whose parts disagree on the facing
    # A part's left-to-right width across the body's up direction, as a fraction of the torso length
    # (hips to shoulders), below which it is seen edge-on and says nothing about the facing.
    min_facing_width: float = Field(0.15, ge=0.0)
    max_gap: int = Field(5, ge=0)  # frames a person may go undetected and still be compared with


def flip_parts(person: PersonKeypoints, parts: Sequence[str]) -> PersonKeypoints:
    """The detection with the left and right joints of `parts` exchanged."""
    order = np.arange(skeleton.NUM_JOINTS)
    for part in parts:
        for left, right in PARTS[part]:
            order[left], order[right] = skeleton.FLIP[left], skeleton.FLIP[right]
    xy, conf = person.xy()[order], person.conf()[order]
    return person.model_copy(update={"joints": xy.tolist(), "confidence": conf.tolist()})


def unseen(person: PersonKeypoints, joints: Sequence[int]) -> PersonKeypoints:
    """The detection with `joints` marked unseen (confidence 0, position 0 as parsed unseen joints)."""
    conf, xy = person.conf(), person.xy()
    conf[list(joints)] = 0.0
    xy[list(joints)] = 0.0
    return person.model_copy(update={"joints": xy.tolist(), "confidence": conf.tolist()})


def _mirror_errors(person: PersonKeypoints, previous: PersonKeypoints, joints: Sequence[int]) -> tuple[float, float] | None:
    """Mean distance (fraction of the person's size) of `joints` to the previous frame's, as detected
    and mirrored; None when fewer than two are seen in both labellings and frames."""
    size = 0.5 * (person.scale() + previous.scale())
    xy, conf, pxy, pconf = person.xy(), person.conf(), previous.xy(), previous.conf()
    mirror = [skeleton.FLIP[j] for j in joints]
    seen = (conf[joints] > 0) & (conf[mirror] > 0) & (pconf[joints] > 0)
    if seen.sum() < 2:
        return None
    j, m = np.asarray(joints)[seen], np.asarray(mirror)[seen]
    return (float(np.linalg.norm(xy[j] - pxy[j], axis=-1).mean()) / size,
            float(np.linalg.norm(xy[m] - pxy[j], axis=-1).mean()) / size)


def swapped_parts(person: PersonKeypoints, previous: PersonKeypoints, config: LateralityConfig) -> list[str]:
    """Parts of `person` whose mirrored labelling matches `previous` (same person, earlier frame) better:
    all of them when the whole body does (the face, small, follows the body), else each part alone."""

    def mirrored_better(joints: Sequence[int]) -> bool:
        errors = _mirror_errors(person, previous, joints)
        return errors is not None and errors[0] > config.min_error and errors[1] < config.flip_ratio * errors[0]

    if mirrored_better([j for pairs in PARTS.values() for pair in pairs for j in pair]):
        return list(PARTS)
    return [part for part, pairs in PARTS.items() if mirrored_better([j for pair in pairs for j in pair])]


def facing_signs(person: PersonKeypoints, min_width: float) -> dict[str, int]:
    """Per part, +1 where it is labelled as facing the camera, -1 as facing away (parts seen edge-on or
    not seen are left out)."""
    xy, conf = person.xy(), person.conf()
    if not all(conf[j] > 0 for j in skeleton.TORSO):
        return {}
    up = xy[[5, 6]].mean(0) - xy[[11, 12]].mean(0)  # hips to shoulders
    out = {}
    for part, (left, right) in FACING_PAIRS.items():
        if conf[left] <= 0 or conf[right] <= 0:
            continue
        lateral = xy[left] - xy[right]
        length2 = float(up @ up)
        if length2 <= 0:
            continue
        # Image y points down: facing the camera, the person's left is at +x while up is -y.
        width = float(up[0] * lateral[1] - up[1] * lateral[0]) / length2
        if abs(width) >= min_width:
            out[part] = 1 if width > 0 else -1
    return out


class TrackMemory:
    """The latest kept detection of each person seen in a sequence, while it has been missing for at most
    `max_gap` frames (with 1, a person dropped in one frame is still compared with in the next). Call
    `update` once per frame of the sequence, with no people for a frame that could not be read."""

    def __init__(self, max_gap: int) -> None:
        self.max_gap = max_gap
        self._frame = 0
        self._seen: list[tuple[int, PersonKeypoints]] = []

    def recent(self) -> list[PersonKeypoints]:
        return [p for f, p in self._seen if self._frame - f <= self.max_gap]

    def update(self, people: Sequence[PersonKeypoints], min_iou: float) -> None:
        self._frame += 1
        kept = [(f, p) for f, p in self._seen if self._frame - f <= self.max_gap
                and all(p.box.iou(q.box) < min_iou for q in people)]
        self._seen = kept + [(self._frame, p) for p in people]


def _same_person(person: PersonKeypoints, previous: Sequence[PersonKeypoints], min_iou: float) -> PersonKeypoints | None:
    best = max(previous, key=lambda q: person.box.iou(q.box), default=None)
    return best if best is not None and person.box.iou(best.box) >= min_iou else None


def fix_laterality(frame: KeypointFrame, previous: Sequence[PersonKeypoints], config: LateralityConfig) -> KeypointFrame:
    """The frame with swapped parts swapped back (track check against `previous`, the recent detections
    of the sequence) and detections whose parts disagree on the facing dropped with a reason."""
    people, skipped = [], list(frame.skipped)
    for person in frame.people:
        before = _same_person(person, previous, config.min_track_iou) if config.track else None
        if before is not None and (parts := swapped_parts(person, before, config)):
            person = flip_parts(person, parts)
        signs = facing_signs(person, config.min_facing_width) if config.facing else {}
        body = {signs[p] for p in ("arms", "legs") if p in signs}
        if len(body) > 1:
            skipped.append(SkippedDetection(image=frame.image, index=person.index,
                                            reason="left/right labelling inconsistent between shoulders and hips"))
            continue
        if body and "face" in signs and signs["face"] not in body:
            person = unseen(person, [j for pair in PARTS["face"] for j in pair])  # the face alone disagrees: not used
        people.append(person)
    skipped.sort(key=lambda s: s.index)
    return frame.model_copy(update={"people": people, "skipped": skipped})


class LateralityTrack:
    """`fix_laterality` over the frames of a sequence, taken in order: each frame's detections checked against the
    recent people of the frames before it (TrackMemory). Call `new_sequence()` between shots or videos, and
    `missed_frame()` for a frame of the sequence that could not be read or detected."""

    def __init__(self, config: LateralityConfig) -> None:
        self.config = config
        self._memory = TrackMemory(config.max_gap)

    def new_sequence(self) -> None:
        self._memory = TrackMemory(self.config.max_gap)

    def missed_frame(self) -> None:
        """The people seen before it are one frame older."""
        self._memory.update([], self.config.min_track_iou)

    def fix(self, frame: KeypointFrame) -> KeypointFrame:
        """The next frame of the sequence, left/right checked (`fix_laterality`), and remembered."""
        frame = fix_laterality(frame, self._memory.recent(), self.config)
        self._memory.update(frame.people, self.config.min_track_iou)
        return frame
