"""Edits of one frame, computed on request (`POST /v1/episodes/{id}/edit`, `sitcoms3d edit`): remove a person, or
insert an object with occlusion by the set and the fitted people.

World coordinates are those of cameras.json. A pose's `unit` says how its position and scale are read: "world"
(the cameras' unit) or "m" (metres, turned into world units with humans.json's `world_scale`; refused where that
is absent).
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Literal

from pydantic import Field, field_validator

from shared.stage_contract import StrictModel

MAX_MESH_BYTES = 4 * 1024 * 1024  # an inline mesh (decoded); base64 makes it 4/3 longer on the wire
MAX_MESH_BASE64_CHARS = (MAX_MESH_BYTES + 2) // 3 * 4

Vec3 = tuple[float, float, float]
Finite = Annotated[float, Field(allow_inf_nan=False)]
FiniteVec3 = tuple[Finite, Finite, Finite]
Colour = tuple[Annotated[int, Field(ge=0, le=255)], Annotated[int, Field(ge=0, le=255)],
               Annotated[int, Field(ge=0, le=255)]]


class ObjectPose(StrictModel):
    """Where the object goes: scaled, rotated (XYZ Euler, degrees, about the object's origin), then moved."""

    position: FiniteVec3 = Field(description="the object's origin in the world")
    rotation_deg: FiniteVec3 = Field((0.0, 0.0, 0.0), description="extrinsic x, y, z rotations in degrees")
    scale: float = Field(1.0, gt=0.0, allow_inf_nan=False, description="uniform scale of the object's own units")
    unit: Literal["world", "m"] = Field("world", description="world: cameras.json units; m: metres "
                                                             "(needs humans.json world_scale)")


class PrimitiveObject(StrictModel):
    """A built-in shape centred on its origin: box (size = x, y, z extents), sphere (diameter size[0]), cylinder
    (diameter size[0], height size[2], axis along z)."""

    source: Literal["primitive"] = "primitive"
    shape: Literal["box", "sphere", "cylinder"]
    size: tuple[Annotated[float, Field(gt=0.0, allow_inf_nan=False)], ...] = Field(
        (1.0, 1.0, 1.0), min_length=3, max_length=3)


class MeshObject(StrictModel):
    """A triangle mesh sent inline: a GLB or OBJ file, base64, at most MAX_MESH_BYTES decoded."""

    source: Literal["mesh"] = "mesh"
    format: Literal["glb", "obj"]
    data_base64: str = Field(max_length=MAX_MESH_BASE64_CHARS)

    @field_validator("data_base64")
    @classmethod
    def _base64(cls, v: str) -> str:
        try:
            base64.b64decode(v, validate=True)
        except (binascii.Error, ValueError):
            raise ValueError("data_base64 is not valid base64") from None
        return v

    def data(self) -> bytes:
        return base64.b64decode(self.data_base64)


EditObject = Annotated[PrimitiveObject | MeshObject, Field(discriminator="source")]


class EditBase(StrictModel):
    frame: str = Field(description="the frame's image_name (cameras.json)")
    render_downscale: float = Field(
        2.0, ge=1.0, le=8.0, allow_inf_nan=False,
        description="the NeRF is rendered at 1/k of the frame's resolution and resized back: it trains at 1/4 (1/8 "
                    "quick) of it by default, so k = 2 loses little and renders 4x fewer rays")


class RemovalFill(StrictModel):
    """Where the set behind a removed person comes from: first the pixels of other frames that see that set
    directly (warped into the frame with the cameras and the NeRF's depth, kept where no person covers them there
    and the depth agrees, their colour matched to the frame around the hole), then the NeRF render (its colour
    matched the same way) where no other frame saw it, then inpainting from the set around the hole where the NeRF
    has no surface."""

    source_frames: int = Field(12, ge=0, le=64, description="at most this many other frames give pixels (0: the "
                                                            "NeRF render alone)")
    candidate_frames: int = Field(48, ge=0, le=512, description="frames tried in turn, the nearest viewpoints "
                                                                "first (each one's person mask read when tried)")
    # 2 -> 8 (bench/apps/editing.py, stride 10, 4 frames): default demo removal PSNR median 18.97 -> 20.29 dB (hole
    # from other frames 53 -> 73 %), seed 11 19.40 -> 19.40 dB; time at 640x360 unchanged (seed 11, 3 frames, twice
    # each: median 2.2-2.3 s, max 8.9-9.3 s at 2 against 9.2-9.7 s at 8)
    checked_frames: int = Field(8, ge=0, le=64, description="of those, at most this many from another viewpoint "
                                                           "(each costs a NeRF depth render of its own)")
    samples: int = Field(3, ge=1, le=16, description="per pixel, the median of this many frames' pixels (the "
                                                     "nearest viewpoints first)")
    # opt-in: default demo 20.29 -> 20.97 dB median (from frames 73 -> 84 %, at 28.5 -> 25.2 dB: the segmentation
    # misses some of a person's pixels that the dilation covered), seed 11 19.40 -> 19.12 dB (83 -> 99 %)
    source_mask: Literal["stored", "segmented"] = Field(
        "stored", description="a source frame's people: stored: its person mask as the ingest stored it (grown by "
                              "the ingest's dilation); segmented: that mask shrunk back by the dilation (the "
                              "segmentation's own pixels), grown by `person_margin_px` only")
    person_margin_px: int = Field(4, ge=0, le=64, description="a source pixel this close to a person of its frame "
                                                              "(its mask) is not used")
    depth_tolerance: float = Field(0.05, gt=0.0, le=1.0, allow_inf_nan=False,
                                   description="a source pixel is used where its set depth (NeRF) agrees with the "
                                               "warped point's within this fraction (seen from another viewpoint)")
    unseen: Literal["nerf", "inpaint"] = Field(
        "nerf", description="the pixels no other frame saw: nerf: the NeRF render (inpainted where it has no "
                            "surface); inpaint: inpainted (OpenCV Telea) from the set around them, the frame's and "
                            "what other frames gave. Inpainting never takes pixels of people")
    colour_match: bool = Field(True, description="each source's (and the NeRF's) colour scaled per channel to the "
                                                 "frame's own person-free pixels around the hole")
    source_boxes: bool = Field(True, description="a source frame's pixels inside the detection boxes (humans.json) "
                                                 "of its fitted people its person mask missed are not used either")
    source_boxes_missed: float = Field(0.2, ge=0.0, le=1.0, allow_inf_nan=False,
                                       description="a fitted person counts as missed by the mask where less than "
                                                   "this share of its box is masked")
    # opt-in: on the default demo's shot003_02 (shot003_00 has nobody detected) removal PSNR 11.81 -> 12.68 dB
    # (track 11) and 13.71 -> 17.56 dB (track 10); seed 11 (shot007_04 has nobody detected) shot007_03 track 12
    # 15.29 -> 15.25 dB; not yet over the bench's frames
    source_missed_frames: bool = Field(False, description="a source frame where nobody was detected (no fitted "
                                                          "people) in a shot whose other frames have people is not "
                                                          "used: its detector missed them, so its empty mask says "
                                                          "nothing")
    # opt-in: the cause of seed 11's poor fill from frames (its sources' people the detector missed: with the
    # sources' true person masks that fill is 19.4 -> 29.5 dB on shot000_00 track 0); bench stride 10, 4 frames:
    # seed 11 from-frames PSNR median 19.42 -> 26.40 dB but from frames 83 -> 68 %, the NeRF fills the rest, removal
    # median 19.17 -> 18.79 dB; default demo unchanged (20.57 dB). With source_mask "segmented" as well: default
    # 20.57 -> 20.81 dB (from frames 72 -> 88 %), seed 11 19.17 -> 19.30 dB (83 -> 82 %), but seed 11's slowest
    # 640x360 edit 4.3 -> 5.2 s CPU (more source pixels to check): not the default yet
    source_absent_tracks: bool = Field(False, description="a source frame's pixels inside the boxes of the tracks "
                                                          "fitted in other frames of its shot but not in it (from "
                                                          "the nearest such frames before and after it) are not used "
                                                          "either: its detector missed those people")
    depth_planes: int = Field(4, ge=0, le=8, description="where the NeRF has no surface in the hole (outside its "
                                                         "scene box), the set's depth from up to this many planes "
                                                         "fitted to the SfM points and the NeRF's surface around the "
                                                         "hole, so that other frames can fill it too (0: none)")


class RemovePerson(EditBase):
    """The track's pixels replaced by the set seen in other frames, else the NeRF's set under the frame's
    appearance; people in front are kept."""

    kind: Literal["remove_person"] = "remove_person"
    track_id: int = Field(ge=0, description="the person's track (humans.json / people.json)")
    dilate_px: int = Field(6, ge=0, le=64, description="the person mask is grown by this many pixels")
    feather_px: int = Field(4, ge=0, le=64, description="the fill fades into the frame over this many pixels")
    fill: RemovalFill = Field(default_factory=RemovalFill)


class InsertObject(EditBase):
    """An object at a world pose, Lambert-shaded, hidden where the set (NeRF depth) or a fitted person is nearer."""

    kind: Literal["insert_object"] = "insert_object"
    object: EditObject
    pose: ObjectPose
    colour: Colour = Field((200, 60, 40), description="RGB albedo")
    # "meshes" by default: on the default and seed-11 demos (bench/apps/editing.py) visible-mask IoU 0.556 / 0.575
    # against the person mask's 0.458 / 0.576, the mask spilling onto the set between people standing close.
    # opt-in: bench/apps/editing.py --parts insertion --stride 10 --frames 4, visible-mask IoU mean with 0.25
    # default demo 0.622 -> 0.470 (boxes the true set hides shown), seed 11 0.364 -> 0.525 (its NeRF's fog);
    # with 0.1: 0.472 / 0.372
    set_depth_margin: float = Field(0.0, ge=0.0, le=1.0, allow_inf_nan=False,
                                    description="the NeRF's set depth is taken this fraction farther before it "
                                                "hides the object (fog pulls a NeRF's expected depth nearer)")
    people_occlusion: Literal["mask", "meshes"] = Field(
        "meshes", description="where the fitted people hide the object: meshes: the bodies' own silhouettes; mask: "
                              "the frame's person mask (the segmentation, its dilation undone), each pixel at the "
                              "depth of the body nearest it")


EditRequest = Annotated[RemovePerson | InsertObject, Field(discriminator="kind")]
