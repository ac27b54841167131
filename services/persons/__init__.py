"""Person detection and person masks (ingest masks actors out of SfM; human fitting reuses the boxes)."""

from services.persons.detector import DetectorConfig, PersonBox, PersonDetector
from services.persons.masker import (
    BoxMasker,
    Masker,
    MaskerConfig,
    MaskerName,
    NoMasker,
    SegmentationMasker,
    build_masker,
    dilate_mask,
)
from services.persons.segmentation import BoxSegment, PersonSegmenter, SegmentationConfig

__all__ = [
    "BoxMasker",
    "BoxSegment",
    "DetectorConfig",
    "Masker",
    "MaskerConfig",
    "MaskerName",
    "NoMasker",
    "PersonBox",
    "PersonDetector",
    "PersonSegmenter",
    "SegmentationConfig",
    "SegmentationMasker",
    "build_masker",
    "dilate_mask",
]
