"""What fitting needs from a body model: parameters -> joints [B,23,3] and vertices [B,V,3], metres.

Two implementations: `AnnyBody` (services/humans/body/anny.py, the default) and `SmplBody`
(services/humans/body/smpl.py, with the user's own model files). The canonical body frame is anny's:
Z up, the body faces -Y, the person's left is +X.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Protocol

import numpy as np
import torch

from services.humans.body.so3 import skew

VertexSet = Literal["none", "subset", "full"]


@dataclasses.dataclass(frozen=True)
class Hinge:
    """A one-way joint: `pose_index` rotates about `axis` (in pose-parameter axes) by a positive angle."""

    name: str
    pose_index: int
    axis: tuple[float, float, float]
    max_angle: float  # radians


@dataclasses.dataclass
class BodyParams:
    """Batched body parameters. `pose` is [B,P,3] axis-angle, `orient` [B,3] axis-angle, `transl` [B,3]
    (metres), `shape` [B,S] (anny: phenotype sliders in [0,1])."""

    pose: torch.Tensor
    orient: torch.Tensor
    transl: torch.Tensor
    shape: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.transl.shape[0])

    def detach(self) -> "BodyParams":
        return BodyParams(*(t.detach().clone() for t in (self.pose, self.orient, self.transl, self.shape)))

    def to(self, dtype: torch.dtype) -> "BodyParams":
        return BodyParams(*(t.to(dtype) for t in (self.pose, self.orient, self.transl, self.shape)))

    def index(self, idx: torch.Tensor | list[int] | slice) -> "BodyParams":
        return BodyParams(self.pose[idx], self.orient[idx], self.transl[idx], self.shape[idx])

    def to_numpy(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name).detach().cpu().numpy() for f in dataclasses.fields(self)}

    @staticmethod
    def cat(items: list["BodyParams"]) -> "BodyParams":
        return BodyParams(*(torch.cat([getattr(p, f.name) for p in items]) for f in dataclasses.fields(BodyParams)))


@dataclasses.dataclass
class BodyOutput:
    joints: torch.Tensor  # [B,23,3] world, metres
    vertices: torch.Tensor | None  # [B,V,3] world (subset or full mesh), or None
    height: torch.Tensor  # [B] standing height of the rest mesh, metres


class BodyModel(Protocol):
    """What fitting needs from a body model."""

    pose_names: tuple[str, ...]
    shape_names: tuple[str, ...]
    hinges: tuple[Hinge, ...]
    dtype: torch.dtype

    @property
    def num_pose(self) -> int: ...

    @property
    def num_shape(self) -> int: ...

    def default_shape(self, batch: int) -> torch.Tensor: ...

    def zero_params(self, batch: int) -> BodyParams: ...

    def shape_state(self, shape: torch.Tensor) -> "ShapeState": ...

    def posed(self, state: "ShapeState", params: BodyParams, vertices: VertexSet = "none") -> BodyOutput: ...

    def forward(self, params: BodyParams, vertices: VertexSet = "none") -> BodyOutput: ...

    def canonical_joints(self, shape: torch.Tensor) -> torch.Tensor: ...

    def release_parameters(self, params: BodyParams, R: torch.Tensor, t: torch.Tensor) -> tuple[str, dict[str, torch.Tensor]]:
        """(block name, parameters) of the bodies in the sitcoms3D release form (`human_data.json`), expressed
        in the frame x' = R x + t of the world (the image's camera frame)."""
        ...

    def shape_for_height(self, height_m: torch.Tensor) -> torch.Tensor: ...

    @property
    def shape_range(self) -> tuple[float, float]:
        """Bounds of every shape parameter; `default_shape` is the average body the shape prior pulls to."""
        ...


    def subset_vertices(self, state: "ShapeState", pose_rot: torch.Tensor) -> torch.Tensor:
        """Canonical-frame vertices for the structure term, pose as rotation matrices [B,P,3,3]."""
        ...

    @property
    def faces(self) -> np.ndarray: ...

    # Optional: `posed_terms(state, pose_rot) -> PosedTerms` (analytic pose Jacobian) enables the
    # Levenberg-Marquardt solver; models without it are fitted with Adam.


class BodyCounts:
    """The interface properties both body models derive alike from `pose_names`, `shape_names`, `_faces`
    and `_subset_idx` (a mixin before torch.nn.Module)."""

    @property
    def num_pose(self) -> int:
        return len(self.pose_names)

    @property
    def num_shape(self) -> int:
        return len(self.shape_names)

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @property
    def subset_size(self) -> int:
        return int(self._subset_idx.numel())


@dataclasses.dataclass
class ShapeState:
    """Everything that depends on shape only (batch B, or 1 to broadcast)."""

    shape: torch.Tensor
    rest_bone_poses: torch.Tensor  # [B,nb,4,4]
    joint_affine: torch.Tensor  # [B,23,nj,3]: A_kb over the bones that drive joints
    rest_subset: torch.Tensor  # [B,S,3] rest positions of the structure vertex subset
    height: torch.Tensor  # [B]

    def _tensors(self) -> tuple[torch.Tensor, ...]:
        # Not dataclasses.astuple: it deep-copies, which autograd tensors refuse.
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def expand(self, batch: int) -> "ShapeState":
        if self.shape.shape[0] == batch:
            return self
        if self.shape.shape[0] != 1:
            raise ValueError(f"shape state has batch {self.shape.shape[0]}, cannot expand to {batch}")
        return ShapeState(*(t.expand(batch, *t.shape[1:]) for t in self._tensors()))

    def index(self, idx: torch.Tensor) -> "ShapeState":
        return ShapeState(*(t[idx] for t in self._tensors()))

    def detach(self) -> "ShapeState":
        return ShapeState(*(t.detach() for t in self._tensors()))


@dataclasses.dataclass
class PosedTerms:
    """Canonical-frame joints [B,23,3] and their pose Jacobian factors: dJ_k/dd_c = -[lever_kc]x gains_c."""

    joints: torch.Tensor
    lever: torch.Tensor  # [B,23,P,3]
    gains: torch.Tensor  # [B,P,3,3]

    def pose_jacobian(self) -> torch.Tensor:
        """[B,23,3,P,3]: d joint / d left-increment of each posed bone's rotation."""
        return -torch.einsum("bkcde,bcef->bkdcf", skew(self.lever), self.gains)

