"""What the fitter solves: its settings, the `Layout` that ties bodies to parameter tables, the `Problem`
(cameras, keypoints, initial values) and the `FitResult`.

A `Problem` is C independent *components* with one common `Layout`: a component is a few bodies
(e.g. the two detections of a candidate pair) seen by a few observations (one person's 2D keypoints
in one camera each). Bodies draw parameters from per-component tables through the layout's index
maps, which is how constraints are written without special cases:

* `root_of`, `pose_of`, `shape_of`: the root (orientation + translation), pose and shape rows of
  each body. Two bodies sharing a shape row are one person; sharing the pose row too, with separate
  roots, is one articulation seen from cameras with unknown extrinsics.
* `glob_pairs`: bodies whose world joints must agree (E_glob, services/humans/fit/terms.py), up to a shared
  displacement of each pair where the problem has a `glob_move` (a Gaussian prior on the person's move).

The energy terms are in terms.py, the solvers (Levenberg-Marquardt, Adam) in solvers.py, the
initial roots (heading search) in init.py.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD

from services.humans.body.interface import BodyModel, BodyParams, ShapeState
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.cameras import Camera
from services.humans.fit.config import FitConfig, Free
from services.humans.fit.structure import StructureTerm
from services.humans.fit.support import SupportSurfaces


@dataclasses.dataclass(frozen=True)
class Layout:
    root_of: tuple[int, ...]
    pose_of: tuple[int, ...]
    shape_of: tuple[int, ...]
    obs_body: tuple[int, ...]  # body of each observation
    glob_pairs: tuple[tuple[int, int], ...] = ()

    @property
    def n_bodies(self) -> int:
        return len(self.root_of)

    @property
    def n_roots(self) -> int:
        return max(self.root_of) + 1

    @property
    def n_poses(self) -> int:
        return max(self.pose_of) + 1

    @property
    def n_shapes(self) -> int:
        return max(self.shape_of) + 1

    @property
    def n_obs(self) -> int:
        return len(self.obs_body)


SINGLE = Layout((0,), (0,), (0,), (0,))
PAIR_GLOB = Layout((0, 1), (0, 1), (0, 0), (0, 1), ((0, 1),))  # calibrated shot change
PAIR_SHARED_POSE = Layout((0, 1), (0, 0), (0, 0), (0, 1))  # unknown extrinsics
ONE_BODY_TWO_VIEWS = Layout((0,), (0,), (0,), (0, 0))  # E_glob taken to the limit: one body


@dataclasses.dataclass
class Problem:
    layout: Layout
    K: torch.Tensor  # [C,O,3,3]
    R: torch.Tensor  # [C,O,3,3] world -> camera
    t: torch.Tensor  # [C,O,3]
    keypoints: torch.Tensor  # [C,O,23,2]
    conf: torch.Tensor  # [C,O,23]
    scale: torch.Tensor  # [C,O] person size, pixels
    orient: torch.Tensor  # [C,nr,3,3] initial root rotations
    transl: torch.Tensor  # [C,nr,3]
    pose: torch.Tensor  # [C,np,P,3] initial axis-angle
    shape: torch.Tensor  # [C,ns,S]
    shape_fixed: bool = False
    structure: StructureTerm | None = None
    support: SupportSurfaces | None = None
    contact: torch.Tensor | None = None  # [C,nb] 1 where the ground-contact term holds the body's feet
    clearance: float = 0.0  # the lowest joint's height above the sole (init.sole_clearance)
    # [C,nb] 1 where the body sits: its hips, not its lowest joint, rest on the support (seat_clearance above it)
    seated: torch.Tensor | None = None
    seat_clearance: float = 0.0
    pose_mean: torch.Tensor | None = None  # [C,np,P,3] axis-angles the pose prior pulls towards (None: the rest pose)
    # Each glob pair's bodies (a, b) may differ by a shared displacement of joints a - joints b with this Gaussian
    # prior: mean [C,G,3] and covariance [C,G,3,3] (metres; None: no displacement, the joints themselves agree)
    glob_move: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def n_components(self) -> int:
        return int(self.keypoints.shape[0])

    @staticmethod
    def build(
        layout: Layout,
        cameras: Sequence[Sequence[Camera]],
        keypoints: np.ndarray,
        conf: np.ndarray,
        scale: np.ndarray,
        orient: np.ndarray,
        transl: np.ndarray,
        shape: torch.Tensor,
        num_pose: int,
        pose: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
        shape_fixed: bool = False,
        structure: StructureTerm | None = None,
        support: SupportSurfaces | None = None,
        contact: np.ndarray | None = None,
        clearance: float = 0.0,
        seated: np.ndarray | None = None,
        seat_clearance: float = 0.0,
        pose_mean: np.ndarray | None = None,
        glob_move: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> "Problem":
        """From numpy: cameras[c][o], keypoints [C,O,23,2], conf [C,O,23], scale [C,O], orient
        [C,nr,3,3], transl [C,nr,3], shape [C,ns,S], pose [C,np,P,3] (zeros if None); contact [C,nb]
        (ones if None) selects the bodies the `support` surfaces hold by their feet; pose_mean [C,np,P,3] the pose
        prior's centre (a pose hypothesis; None: the rest pose); glob_move (mean [C,G,3], covariance [C,G,3,3], m) the
        prior of each glob pair's shared displacement (None: none)."""
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        C = len(cameras)
        K = t([[cam.K for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3, 3)
        R = t([[cam.R for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3, 3)
        tt = t([[cam.t for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3)
        pose_t = torch.zeros(C, layout.n_poses, num_pose, 3, dtype=dtype) if pose is None else t(pose)
        return Problem(
            layout, K, R, tt, t(keypoints), t(conf), t(scale), t(orient), t(transl), pose_t,
            shape.to(dtype).reshape(C, layout.n_shapes, -1).clone(), shape_fixed, structure, support,
            None if support is None else (torch.ones(C, layout.n_bodies, dtype=dtype) if contact is None else t(contact)),
            clearance, None if support is None or seated is None else t(seated), seat_clearance,
            None if pose_mean is None else t(pose_mean), None if glob_move is None else tuple(map(t, glob_move)),
        )


@dataclasses.dataclass
class FitResult:
    params: BodyParams  # [C*nb] bodies, component-major
    joints: torch.Tensor  # [C,nb,23,3] world
    height: torch.Tensor  # [C,nb]
    reproj_px: torch.Tensor  # [C,O] confidence-weighted mean pixel error
    reproj_norm: torch.Tensor  # [C,O] the same / person size, each joint capped at `cap`
    glob_m: torch.Tensor  # [C,G] mean world distance between the paired bodies' joints
    energy: torch.Tensor  # [C] final total energy
    structure_inside: torch.Tensor | None  # [C,nb] subset vertices inside matter
    vertices: torch.Tensor | None  # [C,nb,S,3] structure subset, when a structure term is set
    iterations: int


@dataclasses.dataclass
class Vars:
    """The solver's variables: root rotations as matrices, pose rows as rotation matrices."""

    orient: torch.Tensor  # [C,nr,3,3]
    transl: torch.Tensor  # [C,nr,3]
    pose: torch.Tensor  # [C,np,P,3,3]
    shape: torch.Tensor  # [C,ns,S]

    def where(self, mask: torch.Tensor, other: "Vars") -> "Vars":
        def sel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.where(mask.reshape(-1, *([1] * (a.dim() - 1))), a, b)

        return Vars(sel(self.orient, other.orient), sel(self.transl, other.transl), sel(self.pose, other.pose), sel(self.shape, other.shape))

    def moved(self, d_root: torch.Tensor, d_pose: torch.Tensor, d_shape: torch.Tensor) -> "Vars":
        """The variables after a step: rotation increments applied on the left, translations and shape added."""
        return Vars(
            rotvec_to_rotmat(d_root[..., :3]) @ self.orient,
            self.transl + d_root[..., 3:],
            rotvec_to_rotmat(d_pose) @ self.pose,
            self.shape + d_shape,
        )

    def split(self, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """A step [C,n_par] as root [C,nr,6], pose [C,np,P,3] and shape [C,ns,S] increments."""
        C, nr = self.transl.shape[:2]
        npose, P = self.pose.shape[1:3]
        n_root, n_pose = nr * 6, npose * P * 3
        return (
            delta[:, :n_root].reshape(C, nr, 6),
            delta[:, n_root : n_root + n_pose].reshape(C, npose, P, 3),
            delta[:, n_root + n_pose :].reshape(self.shape.shape),
        )


def index_maps(layout: Layout, C: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat row indices of every body's root, pose and shape: [C*nb] each, component-major."""
    base = torch.arange(C)[:, None]
    roots = (base * layout.n_roots + torch.tensor(layout.root_of)[None]).reshape(-1)
    poses = (base * layout.n_poses + torch.tensor(layout.pose_of)[None]).reshape(-1)
    shapes = (base * layout.n_shapes + torch.tensor(layout.shape_of)[None]).reshape(-1)
    return roots, poses, shapes


@dataclasses.dataclass(frozen=True)
class FitContext:
    """What every term and solver step reads: the model, the problem and the settings."""

    model: BodyModel
    prob: Problem
    cfg: FitConfig
    fixed: ShapeState | None  # the shape state when the problem's shape is fixed
    # The last free shape's state (shape, state): a root-only stage, a pose-only one and a rejected step's retry
    # evaluate the same sliders again, and shape_state is a third of a fit's forward.
    last_shape: list = dataclasses.field(default_factory=list, compare=False)
    # E_glob's move-prior whitening (terms.Glob), made by the first Glob of the fit: energy_terms builds the terms
    # anew at every evaluation.
    glob_whitening: list = dataclasses.field(default_factory=list, compare=False)

    def shape_state(self, shape: torch.Tensor) -> ShapeState:
        """The model's state for sliders [B,S] (`fixed` when the shape is), reused while the sliders are equal."""
        if self.fixed is not None:
            return self.fixed
        if shape.requires_grad or fwAD.unpack_dual(shape).tangent is not None:  # a graph or tangents through them
            return self.model.shape_state(shape)
        last = self.last_shape[0] if self.last_shape else None
        if not (last is not None and last.dtype == shape.dtype and last.device == shape.device and torch.equal(last, shape)):
            self.last_shape[:] = [shape.clone(), self.model.shape_state(shape)]
        return self.last_shape[1]


@dataclasses.dataclass
class Bodies:
    """The bodies at the current variables (forward.py): what the energies read."""

    joints: torch.Tensor  # [C,nb,23,3] world
    height: torch.Tensor  # [C,ns]
    posed: object  # the model's posed terms (pose Jacobian factors), or canonical joints
    vertices: torch.Tensor | None  # [C,nb,S,3] structure subset, world


@dataclasses.dataclass
class Jacobians:
    """Derivatives of the bodies w.r.t. one component's parameters (jacobians.py), n_par columns:
    each root (6: rotation increment, translation), each pose row (P*3), each shape row (S)."""

    joints: torch.Tensor  # [C,nb,23,3,n_par] world joints
    free: tuple[Free, ...]
    phi: torch.Tensor | None  # [C,np,P,3,n_par] pose axis-angles, when the pose is free
    shape: torch.Tensor | None  # [C,ns,S,n_par] shape sliders, when the shape is free
    height: torch.Tensor | None  # [C,ns,S] height w.r.t. the sliders, when the shape is free
