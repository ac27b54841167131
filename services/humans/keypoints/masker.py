"""The ingest's "people" masker: person pixels of everyone the keypoint front end finds (KeypointDetector: detector
boxes, BlazePose on the whole frame and its peel passes), not only of the box detector's boxes: on two generated
sitcom episodes 78 % and 89 % of the true person pixels against 57 % and 46 % (the ingest config's `masker`). A
person left unmasked puts features on a moving body into SfM, trains the NeRF on it, and is a hole the editing
stage does not see."""

from __future__ import annotations

import numpy as np

from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.sources import KeypointDetector
from services.persons.detector import PersonBox
from services.persons.masker import MaskerConfig, segmented_mask
from services.persons.segmentation import PersonSegmenter


class PeopleMasker:
    """Segmented person pixels inside the box of each person found and of each box detector box (the whole box where
    segmentation finds nothing, as the segmentation masker does), dilated. Each frame on its own: a mask needs no
    left/right labels, so the front end's check against earlier frames is not run."""

    def __init__(self, config: MaskerConfig, keypoints: KeypointsConfig) -> None:
        self.config = config
        self.segmenter = PersonSegmenter(config.segmentation)
        # one segmentation model for the front end's person-mask check and the mask, where their settings agree
        shared = self.segmenter if keypoints.segmentation == config.segmentation else None
        self.keypoints = KeypointDetector(keypoints, segmenter=shared)

    def mask(self, image_rgb: np.ndarray) -> np.ndarray:
        frame, detector_boxes = self.keypoints.detect_alone(image_rgb, "frame to mask")
        boxes = [PersonBox(x0=b.x0, y0=b.y0, x1=b.x1, y1=b.y1, score=1.0)
                 for b in [p.box for p in frame.people] + detector_boxes]
        return segmented_mask(self.segmenter, image_rgb, boxes, self.config)

    def close(self) -> None:
        self.keypoints.close()
        self.segmenter.close()
