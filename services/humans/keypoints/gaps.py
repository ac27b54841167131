"""People a frame's detection missed but a nearby frame of the same shot found (`KeypointsConfig.track_gaps`).

A person's box scores under the box detector's confident bar in some frames of a shot, and BlazePose under the bar a
candidate box needs (a back view, a body half in shadow), while a frame or two away the same person is found. There
the nearby detection confirms the candidate: BlazePose runs on this frame's detector box that overlaps the found
one's, with the checks every detection passes, and a person kept so can confirm the next frame's. A carried box
without a detector box under it is not tried: on the generated episode BlazePose then found figures in the wall
texture (17 of 22 people carried so were none)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.humans.keypoints.config import TrackGapConfig
from services.humans.keypoints.laterality import fix_laterality
from services.humans.keypoints.sources import SAME_PERSON, KeypointDetector, refused_boxes
from services.humans.reid import keypoint_similarity
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints

@dataclass
class GapFill:
    """What the pass did: frames decoded again, BlazePose runs on carried boxes, and the people kept per frame."""

    frames_read: int = 0
    tries: int = 0
    added: dict[str, list[PersonKeypoints]] = field(default_factory=dict)

    @property
    def people(self) -> int:
        return sum(len(v) for v in self.added.values())


def carried_boxes(frame: KeypointFrame, nearby: Sequence[KeypointFrame], same_iou: float) -> list[PersonKeypoints]:
    """The detections of `nearby` frames (nearest first) that no person of `frame`, nor a nearer one of them, overlaps."""
    out: list[PersonKeypoints] = []
    for other in nearby:
        for p in other.people:
            if all(p.box.iou(q.box) < same_iou for q in [*frame.people, *out]):
                out.append(p)
    return out


def refind(detector: KeypointDetector, rgb: np.ndarray, frame: KeypointFrame, source: PersonKeypoints,
           boxes: Sequence[Box], conf: TrackGapConfig) -> PersonKeypoints | None:
    """The person of `source` (a nearby frame's detection) in this frame, found by BlazePose on the frame's own
    detector box that yielded nobody (`refused_boxes`) and overlaps the source's by `conf.box_iou`, or None. The
    person takes that box's detection index."""
    best = max(refused_boxes(frame, boxes), key=lambda ib: source.box.iou(ib[1]), default=None)
    if best is None or source.box.iou(best[1]) < conf.box_iou:
        return None
    index, box = best
    item = detector.pose.estimate_person(rgb, box, [p.box for p in frame.people], image=frame.image, index=index)
    if not isinstance(item, PersonKeypoints) or item.score < conf.min_score:
        return None
    if any(keypoint_similarity(item, p) >= SAME_PERSON for p in frame.people):
        return None
    one = detector.on_person_masks(rgb, KeypointFrame(image=frame.image, people=[item]))
    one = fix_laterality(one, [source], detector.conf.laterality)
    return one.people[0] if one.people else None


Refind = Callable[[np.ndarray, KeypointFrame, PersonKeypoints, Sequence[Box]], "PersonKeypoints | None"]


def fill_track_gaps(shots: Sequence[Sequence[str]], found: dict[str, KeypointFrame],
                    boxes: Mapping[str, Sequence[Box]], find: Refind, read_rgb: Callable[[str], np.ndarray | None],
                    conf: TrackGapConfig,
                    check: Callable[[str], None] = lambda name: None) -> tuple[dict[str, KeypointFrame], GapFill]:
    """`found` with the people confirmed by nearby frames. `shots`: each shot's frame names in order; `boxes`: each
    frame's detector boxes; `find(rgb, frame, source, boxes)`: the person of a nearby frame's detection `source` in
    this frame, or None (`refind`); `read_rgb(name)`: a frame's RGB (None: unreadable, left as it is); `check(name)`:
    before each frame read. A frame is read only where a detector box of its own lies under a nearby person."""
    out, report = dict(found), GapFill()
    if not conf.enabled:
        return out, report
    for names in shots:
        for order in (list(names), list(reversed(names))):
            for k, name in enumerate(order):
                nearby = [out[n] for n in reversed(order[max(0, k - conf.max_gap):k])]
                own = boxes.get(name, ())
                refused = [b for _, b in refused_boxes(out[name], own)]
                sources = [s for s in carried_boxes(out[name], nearby, conf.same_iou)
                           if any(s.box.iou(b) >= conf.box_iou for b in refused)]
                if not sources:
                    continue
                check(name)
                rgb = read_rgb(name)
                if rgb is None:
                    continue
                report.frames_read += 1
                frame = out[name]
                for source in sources:
                    report.tries += 1
                    person = find(rgb, frame, source, own)
                    if person is not None:  # its box is no longer a skipped detection
                        frame = frame.model_copy(update={
                            "people": sorted([*frame.people, person], key=lambda q: q.index),
                            "skipped": [k for k in frame.skipped if k.index != person.index]})
                        report.added.setdefault(name, []).append(person)
                out[name] = frame
    return out, report
