"""Edits of one frame from the 3D: remove a person, insert an object (computed on request, like renders)."""

from __future__ import annotations

from fastapi import APIRouter, Body, Depends
from fastapi.responses import Response

from services.api.deps import AppServices, get_services, get_tenant
from services.api.routes.scene import _ERRORS, _PNG
from services.api.services import editing as editing_service
from shared.contracts.editing import EditRequest

router = APIRouter(prefix="/v1/episodes", tags=["editing"])

_EDITED_PNG = {200: {**_PNG[200], "description": "the edited frame: 8-bit RGB PNG of the frame's size"}}


@router.post("/{episode_id}/edit", response_class=Response, responses={**_EDITED_PNG, **_ERRORS})
def edit(episode_id: str, body: EditRequest = Body(...), tenant: str = Depends(get_tenant),
         svc: AppServices = Depends(get_services)) -> Response:
    """One frame edited: `remove_person` (the track's pixels filled with the NeRF's set under the frame's
    appearance, people in front kept) or `insert_object` (a primitive or an inline GLB/OBJ at a world pose, hidden by
    the set's depth and the fitted people). Needs the nerf and humans stages; the JSON body is capped at the
    server's max_json_body_bytes, which bounds an inline mesh."""
    return Response(editing_service.edit_png(svc, episode_id, tenant, body), media_type="image/png")
