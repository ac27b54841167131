"""People of an episode: tracks with heights, and the fitted bodies of one frame (the humans stage's artifacts)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from services.api.deps import AppServices, get_services, get_tenant
from services.api.schemas import ErrorResponse
from services.api.services.episodes import episode_store, stage_state
from shared.contracts import artifacts as keys
from shared.contracts.humans import FrameHumans, HumansFile, PeopleFile
from shared.contracts.jobs import EpisodeRecord, Stage
from shared.errors import ErrorCode, Sitcoms3dError

router = APIRouter(prefix="/v1/episodes", tags=["humans"])

_ERRORS = {code: {"model": ErrorResponse} for code in (401, 404, 409)}


def _missing(svc: AppServices, episode: EpisodeRecord, what: str) -> Sitcoms3dError:
    state = stage_state(svc, episode, Stage.HUMANS)
    return Sitcoms3dError(f"{what} are not available yet (humans job: {state})", ErrorCode.MISSING_ARTIFACT)


@router.get("/{episode_id}/people", response_model=PeopleFile, response_model_by_alias=True, responses=_ERRORS)
def get_people(episode_id: str, tenant: str = Depends(get_tenant), svc: AppServices = Depends(get_services)) -> PeopleFile:
    """Every person of the episode: one track id across shots, frames seen, height estimate."""
    episode, store = episode_store(svc, episode_id, tenant)
    if not store.exists(keys.HUMANS_PEOPLE):
        raise _missing(svc, episode, "people")
    return store.get_model(keys.HUMANS_PEOPLE, PeopleFile)


@router.get("/{episode_id}/frames/{frame:path}/humans", response_model=FrameHumans, responses=_ERRORS)
def get_frame_humans(episode_id: str, frame: str, tenant: str = Depends(get_tenant),
                     svc: AppServices = Depends(get_services)) -> FrameHumans:
    """The fitted people of one frame (`frame` is its image_name, which may contain '/')."""
    episode, store = episode_store(svc, episode_id, tenant)
    if not store.exists(keys.HUMANS):
        raise _missing(svc, episode, "fitted humans")
    found = store.get_model(keys.HUMANS, HumansFile).frame(frame)
    if found is None:
        raise Sitcoms3dError(f"episode {episode_id} has no registered frame {frame!r}", ErrorCode.NOT_FOUND)
    return found
