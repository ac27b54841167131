"""The re-ID baselines without 3D (evaluation/reid/baselines.py) at every true shot change of a generated episode,
on the stage's own detections (humans/keypoints.json) and frames (the store's frames/), scored like ours."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from evaluation.episode.score import ReidScore, score_reid_matches
from evaluation.reid.baselines import (
    AppearanceBaselineConfig,
    PositionBaselineConfig,
    appearance_cost,
    assign,
    position_cost,
)
from shared.contracts import artifacts as keys
from shared.contracts.keypoints import KeypointFrame, KeypointsFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.store.base import ObjectStore
from services.humans.keypoints.sources import decode_rgb

Matcher = Callable[[str, KeypointFrame, str, KeypointFrame], list[tuple[int, int]]]


def _rgb(store: ObjectStore, image_name: str) -> np.ndarray:
    return decode_rgb(store.get_bytes(keys.FRAMES_PREFIX + image_name), image_name)  # as the stage decodes frames


def appearance_matcher(store: ObjectStore, config: AppearanceBaselineConfig | None = None) -> Matcher:
    cfg = config or AppearanceBaselineConfig()

    def matcher(name_a: str, a: KeypointFrame, name_b: str, b: KeypointFrame) -> list[tuple[int, int]]:
        cost = appearance_cost(_rgb(store, name_a), [p.box for p in a.people], _rgb(store, name_b),
                               [p.box for p in b.people], cfg)
        return assign(cost, cfg.threshold)

    return matcher


def position_matcher(sizes: dict[str, tuple[int, int]], config: PositionBaselineConfig | None = None) -> Matcher:
    """`sizes`: image name -> (width, height)."""
    cfg = config or PositionBaselineConfig()

    def matcher(name_a: str, a: KeypointFrame, name_b: str, b: KeypointFrame) -> list[tuple[int, int]]:
        cost = position_cost([p.box for p in a.people], sizes[name_a], [p.box for p in b.people], sizes[name_b], cfg)
        return assign(cost, cfg.threshold)

    return matcher


def baseline_matches(matcher: Matcher, keypoints: KeypointsFile, truth: SyntheticTruth
                     ) -> dict[tuple[str, str], list[tuple[int, int]]]:
    frames = {f.image: f for f in keypoints.frames}
    out = {}
    for change in truth.shot_changes:
        a, b = frames.get(change.frame_a), frames.get(change.frame_b)
        if a is not None and b is not None and a.people and b.people:
            out[(change.frame_a, change.frame_b)] = matcher(change.frame_a, a, change.frame_b, b)
    return out


def score_reid_baselines(store: ObjectStore, truth: SyntheticTruth) -> dict[str, ReidScore]:
    """{"appearance": ..., "2d_position": ...} on the run's detections."""
    keypoints = store.get_model(keys.HUMANS_KEYPOINTS, KeypointsFile)
    sizes = {f.image_name: (f.width, f.height) for f in truth.cameras.frames}
    return {name: score_reid_matches(baseline_matches(m, keypoints, truth), keypoints, truth)
            for name, m in (("appearance", appearance_matcher(store)), ("2d_position", position_matcher(sizes)))}
