"""The trained NeRF of an episode: scene metadata, and renders of the static set from any camera."""

from __future__ import annotations

from fastapi import APIRouter, Depends
from fastapi.responses import Response

from services.api.deps import AppServices, get_services, get_tenant
from services.api.schemas import ErrorResponse
from services.api.services import scene as scene_service
from shared.contracts.scene import RenderRequest, SceneInfo

router = APIRouter(prefix="/v1/episodes", tags=["scene"])

_ERRORS = {code: {"model": ErrorResponse} for code in (401, 404, 409, 422)}

_PNG = {200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
              "description": "PNG: 8-bit RGB, or (output=depth) 16-bit grey z-depth in world units x 1000, "
                             "0 where no surface"}}


@router.get("/{episode_id}/scene", response_model=SceneInfo, response_model_by_alias=True, responses=_ERRORS)
def get_scene(episode_id: str, tenant: str = Depends(get_tenant),
              svc: AppServices = Depends(get_services)) -> SceneInfo:
    """The trained NeRF: scene box, training summary, views, density grid, artifact keys, appearance frames."""
    return scene_service.scene_info(svc, episode_id, tenant)


@router.post("/{episode_id}/render", response_class=Response, responses={**_PNG, **_ERRORS})
def render(episode_id: str, body: RenderRequest, tenant: str = Depends(get_tenant),
           svc: AppServices = Depends(get_services)) -> Response:
    """Render the static set from a pinhole camera (OpenCV axes, world units, like cameras.json frames)."""
    return Response(scene_service.render_png(svc, episode_id, tenant, body), media_type="image/png")
