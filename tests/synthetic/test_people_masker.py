"""The ingest's default person masker on a generated episode, against the truth's person labels: the "people" masker
(the keypoint front end's people, segmented) covers the people, where the box detector's boxes alone miss many, and
its mask stays on them."""

from __future__ import annotations

import pytest

from bench.sitcom.masks import score_masker
from services.ingest.config import IngestConfig
from shared.synthetic.sitcom import SitcomEpisode


def test_the_default_masker_is_the_people_masker():
    assert IngestConfig().masker == "people"


def test_people_masker_covers_the_people_the_box_detector_misses(episode: SitcomEpisode):
    pytest.importorskip("mediapipe")
    people = score_masker(episode.root, "people")
    boxes_only = score_masker(episode.root, "segmentation")
    masked, alone = people["person_pixels_masked"], boxes_only["person_pixels_masked"]
    assert masked >= 0.8, f"people masker covers {masked:.0%} of the true person pixels"
    assert masked >= alone + 0.1, f"people {masked:.0%} against the detector's boxes {alone:.0%}"
    assert people["mask_on_person"] >= 0.85, f"only {people['mask_on_person']:.0%} of the mask on a person"
