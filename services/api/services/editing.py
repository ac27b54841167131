"""Edits of a frame on request (person removal, object insertion), bounded like renders: one RenderGate slot, the
frame's pixels under render_max_pixels, the NeRF rendered in bands within render_time_limit_s."""

from __future__ import annotations

import cv2

from services.api.deps import AppServices
from services.api.services.episodes import episode_store
from services.api.services.scene import body_model, loaded_model, render_bands
from services.editing.episode import appearance_index, apply_edit, frame_scene
from services.nerf.export import appearance_of
from shared.contracts.editing import EditRequest
from shared.errors import InputError


def edit_png(svc: AppServices, episode_id: str, tenant: str, request: EditRequest) -> bytes:
    """The edited frame as an 8-bit RGB PNG."""
    episode, store = episode_store(svc, episode_id, tenant)
    scene = frame_scene(store, request.frame)  # typed errors for an unknown frame, missing cameras / humans
    pixels = scene.frame.width * scene.frame.height
    if pixels > svc.settings.render_max_pixels:
        raise InputError(f"frame {request.frame!r} is {pixels} pixels, more than the "
                         f"{svc.settings.render_max_pixels} this server renders")
    with svc.render_gate.slot(svc.settings.render_time_limit_s) as budget:
        loaded = loaded_model(svc, episode, store)
        app = appearance_of(loaded.model, appearance_index(loaded.image_names, scene.cameras, request.frame))

        def render(K, c2w, width, height):
            return render_bands(loaded.model, K, c2w, width, height, app, svc.settings.render_band_pixels, budget)

        image = apply_edit(request, scene, lambda: body_model(svc, scene.body_model), render)
    ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    assert ok, "PNG encoding failed"
    return png.tobytes()
