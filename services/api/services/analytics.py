"""The analytics stage's documents for the API: one frame's gaze, and the episode's numbers."""

from __future__ import annotations

from services.api.deps import AppServices
from services.api.services.episodes import episode_store, stage_state
from shared.contracts import artifacts as keys
from shared.contracts.analytics import AnalyticsFile, FrameGaze, GazeFile
from shared.contracts.jobs import EpisodeRecord, Stage
from shared.errors import ErrorCode, MissingArtifact, Sitcoms3dError
from shared.store.base import PrefixedStore


def _require(svc: AppServices, episode: EpisodeRecord, store: PrefixedStore, key: str, what: str) -> None:
    if not store.exists(key):
        raise MissingArtifact(f"{what} is not available yet (analytics job: "
                              f"{stage_state(svc, episode, Stage.ANALYTICS)}; missing {key})")


def frame_gaze(svc: AppServices, episode_id: str, tenant: str, frame: str) -> FrameGaze:
    episode, store = episode_store(svc, episode_id, tenant)
    _require(svc, episode, store, keys.ANALYTICS_GAZE, "gaze")
    found = store.get_model(keys.ANALYTICS_GAZE, GazeFile).frame(frame)
    if found is None:
        raise Sitcoms3dError(f"episode {episode_id} has no frame {frame!r}", ErrorCode.NOT_FOUND)
    return found


def episode_analytics(svc: AppServices, episode_id: str, tenant: str) -> AnalyticsFile:
    episode, store = episode_store(svc, episode_id, tenant)
    _require(svc, episode, store, keys.ANALYTICS, "the analytics")
    return store.get_model(keys.ANALYTICS, AnalyticsFile)
