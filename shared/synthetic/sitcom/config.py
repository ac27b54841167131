"""Typed settings of a generated sitcom episode (and of a season of them on one set).

Every value is checked when the config is built, before anything is rendered: a value out of range is an
`InputError` naming the key (`sitcom_config` turns pydantic's errors into one)."""

from __future__ import annotations

from typing import Any

from pydantic import Field, ValidationError, model_validator

from shared.errors import InputError
from shared.stage_contract import StrictModel


class SitcomEpisodeConfig(StrictModel):
    """One episode: a set, actors, recurring cameras, shots cut between them."""

    seed: int = Field(0, ge=0)
    set_seed: int | None = Field(None, ge=0)  # the set's geometry and textures; None: from `seed`
    width: int = Field(640, ge=64, le=3840)
    height: int = Field(360, ge=64, le=2160)
    fps: float = Field(3.0, gt=0.0, le=30.0)  # rendered frames per second (frames and the mp4)
    n_actors: int = Field(3, ge=2, le=4)
    n_cameras: int = Field(4, ge=2, le=5)  # recurring camera rigs (the brief's 3-5; 2 for tiny tests)
    n_shots: int = Field(8, ge=2, le=400)
    shot_seconds: tuple[float, float] = (1.0, 4.0)
    actor_height_m: tuple[float, float] = (1.55, 1.95)
    focal_range: tuple[float, float] = (0.6, 1.5)  # focal in units of the image width, widest to longest lens
    zoom: float = Field(0.35, ge=0.0, le=1.0)  # the zooming camera's focal change within a shot (fraction)
    occlusion: float = Field(0.5, ge=0.0, le=1.0)  # how often a camera is placed with an actor in front of another
    motion_blur: int = Field(1, ge=1, le=8)  # sub-frame renders averaged over the shutter (1: none)
    lighting_change: float = Field(0.15, ge=0.0, le=0.5)  # per-shot gain/tint spread of the lighting
    supersample: int = Field(2, ge=1, le=4)
    texels_per_m: float = Field(200.0, gt=20.0, le=1000.0)
    write_video: bool = True
    write_set_depth: bool = True

    @model_validator(mode="after")
    def _ranges(self) -> "SitcomEpisodeConfig":
        for name, (lo_ok, hi_ok) in (("shot_seconds", (0.2, 60.0)), ("actor_height_m", (1.4, 2.05)),
                                     ("focal_range", (0.3, 4.0))):
            lo, hi = getattr(self, name)
            if not (lo_ok <= lo <= hi <= hi_ok):
                raise ValueError(f"{name}: need {lo_ok} <= low <= high <= {hi_ok}, got ({lo}, {hi})")
        if self.shot_seconds[0] * self.fps < 1.0:
            raise ValueError(f"shot_seconds: the shortest shot ({self.shot_seconds[0]} s) at fps {self.fps} "
                             "has no frame")
        return self


class SitcomSeasonConfig(StrictModel):
    """Several episodes of one set (same geometry and textures), for scale tests."""

    n_episodes: int = Field(6, ge=1, le=100)
    episode: SitcomEpisodeConfig = Field(default_factory=lambda: SitcomEpisodeConfig(n_shots=51, fps=1.0))

    def shot_changes(self) -> int:
        return self.n_episodes * (self.episode.n_shots - 1)


def sitcom_config(values: dict[str, Any] | None = None) -> SitcomEpisodeConfig:
    """A validated config, or an InputError listing every bad key."""
    try:
        return SitcomEpisodeConfig.model_validate(values or {})
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'config'}: {e['msg']}" for e in exc.errors())
        raise InputError(f"invalid sitcom episode settings: {problems}") from exc
