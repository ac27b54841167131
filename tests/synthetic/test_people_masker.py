"""The ingest's default person masker on a generated episode, against the truth's person labels: the "people" masker
(the keypoint front end's people, segmented) covers the people, where the box detector's boxes alone miss many."""

from __future__ import annotations

import cv2
import pytest

from services.ingest.config import IngestConfig
from services.persons.masker import build_masker
from shared.synthetic.sitcom import SitcomEpisode


def _person_pixel_recall(episode: SitcomEpisode, name: str) -> float:
    config = IngestConfig()
    masker = build_masker(name, config.masker_config(), config.keypoints)
    seen = covered = 0
    try:
        for frame in episode.truth.frames:
            labels = cv2.imread(str(episode.truth_path.parent / frame.labels), cv2.IMREAD_UNCHANGED) > 0
            rgb = cv2.cvtColor(cv2.imread(str(episode.episode_dir / frame.image_name)), cv2.COLOR_BGR2RGB)
            mask = masker.mask(rgb) > 0
            seen += int(labels.sum())
            covered += int((labels & mask).sum())
    finally:
        getattr(masker, "close", lambda: None)()
    return covered / max(seen, 1)


def test_the_default_masker_is_the_people_masker():
    assert IngestConfig().masker == "people"


def test_people_masker_covers_the_people_the_box_detector_misses(episode: SitcomEpisode):
    pytest.importorskip("mediapipe")
    people = _person_pixel_recall(episode, "people")
    boxes_only = _person_pixel_recall(episode, "segmentation")
    assert people >= 0.8, f"people masker covers {people:.0%} of the true person pixels"
    assert people >= boxes_only + 0.1, f"people {people:.0%} against the detector's boxes {boxes_only:.0%}"
