"""How far a density grid can stand for the set's geometry: the NeRF stage measures it (`assess_grid` in
density_grid.py) and stores it in the grid file; the human fitter uses E_structure only on a trusted grid.
Importable without torch (stage configs hold `GridQualityConfig`)."""

from __future__ import annotations

from pydantic import Field

from shared.stage_contract import StrictModel


class GridQualityConfig(StrictModel):
    """When a density grid is trusted as the set's geometry (the human fitter's E_structure)."""

    max_points_hidden: float = Field(0.3, ge=0.0, le=1.0)  # sparse points hidden from their nearest camera
    max_opaque_seen: float = Field(0.5, ge=0.0, le=1.0)  # dense share of the volume the cameras see
    voxel_opacity: float = Field(0.1, gt=0.0, lt=1.0)  # a voxel is dense when one voxel of it is this opaque
    min_points: int = Field(50, ge=1)  # fewer checkable sparse points: decided on the opaque share alone
    sample_voxels: int = Field(65536, ge=1)
    sight_voxels: int = Field(8192, ge=1)  # of the framed ones, whose sight line is checked (seen or behind matter)
    sample_points: int = Field(2000, ge=1)
    seed: int = 0


class GridQuality(StrictModel):
    """Fog and floaters in a density grid. A sparse SfM point was seen by its cameras, so the line of sight from
    the nearest camera that frames it must be clear up to it: `points_hidden` is the share of points for which
    the grid makes that segment (to 95 % of the way) more than 50 % opaque. `opaque_seen` is the share of the
    voxels some camera sees (framed, and the sight line from the nearest such camera at most 50 % opaque, as for the
    points: the volume behind the floor or a wall is not seen) that are dense (one voxel length `voxel_opacity` opaque, 10 %): a set is mostly
    air, fog is not."""

    opaque_seen: float
    voxels_seen: int
    points_hidden: float | None  # None: no sparse points in the grid
    points_checked: int
    trusted: bool
    reason: str
