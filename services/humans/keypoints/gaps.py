"""People a frame's detection missed but a nearby frame of the same shot found (`KeypointsConfig.track_gaps`).

The box detector misses a person in some frames of a shot and finds the same person a frame or two later (a back
view, a box scored just under the candidate bar). The found detection's box is carried into the frames around it and
BlazePose is run there, with the checks every detection passes; a person found so can be carried on."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.humans.keypoints.config import TrackGapConfig
from services.humans.keypoints.laterality import fix_laterality
from services.humans.keypoints.sources import KeypointDetector
from services.humans.reid import keypoint_similarity
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints

SAME_PERSON_SIMILARITY = 0.7  # as `sources.dedupe`: keypoints this similar to a frame's person are that person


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
           conf: TrackGapConfig) -> PersonKeypoints | None:
    """The person of `source` (a nearby frame's detection) in this frame, found by BlazePose on its box, or None."""
    index = 1 + max([p.index for p in frame.people] + [s.index for s in frame.skipped], default=-1)
    item = detector.pose.estimate_person(rgb, source.box, [p.box for p in frame.people], image=frame.image, index=index)
    if not isinstance(item, PersonKeypoints) or item.score < conf.min_score:
        return None
    if any(keypoint_similarity(item, p) >= SAME_PERSON_SIMILARITY for p in frame.people):
        return None
    one = detector.on_person_masks(rgb, KeypointFrame(image=frame.image, people=[item]))
    one = fix_laterality(one, [source], detector.conf.laterality)
    return one.people[0] if one.people else None


Refind = Callable[[np.ndarray, KeypointFrame, PersonKeypoints], "PersonKeypoints | None"]


def fill_track_gaps(shots: Sequence[Sequence[str]], found: dict[str, KeypointFrame], find: Refind,
                    read_rgb: Callable[[str], np.ndarray | None], conf: TrackGapConfig,
                    check: Callable[[str], None] = lambda name: None) -> tuple[dict[str, KeypointFrame], GapFill]:
    """`found` with the people carried into the frames that missed them. `shots`: each shot's frame names in order;
    `find(rgb, frame, source)`: the person of a nearby frame's detection `source` in this frame, or None (`refind`);
    `read_rgb(name)`: a frame's RGB (None: unreadable, left as it is); `check(name)`: before each frame decoded."""
    out, report = dict(found), GapFill()
    if not conf.enabled:
        return out, report
    for names in shots:
        for order in (list(names), list(reversed(names))):
            for k, name in enumerate(order):
                nearby = [out[n] for n in reversed(order[max(0, k - conf.max_gap):k])]
                sources = carried_boxes(out[name], nearby, conf.same_iou)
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
                    person = find(rgb, frame, source)
                    if person is not None:
                        frame = frame.model_copy(update={"people": [*frame.people, person]})
                        report.added.setdefault(name, []).append(person)
                out[name] = frame
    return out, report
