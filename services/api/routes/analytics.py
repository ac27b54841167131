"""Gaze and cinematography analytics of an episode (the analytics stage's artifacts; its plots are artifacts
under analytics/plots/, fetched with the jobs' artifact route)."""

from __future__ import annotations

from fastapi import APIRouter, Depends

from services.api.deps import AppServices, get_services, get_tenant
from services.api.schemas import ErrorResponse
from services.api.services import analytics
from shared.contracts.analytics import AnalyticsFile, FrameGaze

router = APIRouter(prefix="/v1/episodes", tags=["analytics"])

_ERRORS = {code: {"model": ErrorResponse} for code in (401, 404, 409)}


@router.get("/{episode_id}/frames/{frame:path}/gaze", response_model=FrameGaze, responses=_ERRORS)
def get_frame_gaze(episode_id: str, frame: str, tenant: str = Depends(get_tenant),
                   svc: AppServices = Depends(get_services)) -> FrameGaze:
    """Each fitted person's gaze ray in one frame (`frame` is its image_name) and what it meets."""
    return analytics.frame_gaze(svc, episode_id, tenant, frame)


@router.get("/{episode_id}/analytics", response_model=AnalyticsFile, response_model_by_alias=True,
            responses=_ERRORS)
def get_analytics(episode_id: str, tenant: str = Depends(get_tenant),
                  svc: AppServices = Depends(get_services)) -> AnalyticsFile:
    """Per frame: field of view, focal, camera height and tilt, people's distance and shot scale, movement; per shot
    its statistics; who looks at whom per shot; the episode's histograms, screen time and plot keys."""
    return analytics.episode_analytics(svc, episode_id, tenant)
