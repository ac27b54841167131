"""Parametric body models behind one interface: parameters -> joints [B,23,3] and vertices [B,V,3], metres.

`AnnyBody` (default) wraps NAVER LABS' anny (Apache-2.0 code, CC0 MakeHuman assets):

* shape: anny's six phenotype sliders (gender, age, muscle, weight, height, proportions) in [0, 1];
  the height slider (with the others) sets the body's scale;
* pose: one axis-angle per *major* body bone (spine, neck, head, clavicles, shoulders, elbows, hips,
  knees, ankles) in anny's "local-ref" parameterisation (rotation axes are world-aligned at the
  reference pose); fingers, toes, face and twist bones stay at rest;
* global orientation (axis-angle) about the body root, which sits about 3 cm above the hip centre,
  and translation of that root. The canonical body frame is anny's: Z up, the body faces -Y,
  the person's left is +X.

The forward is written for CPU fitting. Linear blend skinning is linear in the rest vertices, so
a joint regressed from vertices is J_k = sum_b T_b A_kb with A_kb = sum_v W_kv w_vb [v_rest; 1]:
joints come from the ~50 bone transforms without skinning a single vertex, exactly. A_kb is affine
in the blendshape coefficients, precomputed once. A `ShapeState` caches everything that depends on
shape alone, so fits with a fixed shape pay only the kinematic chain. Vertices are skinned only when
asked: a spatially even subset (for the structure term) or the full mesh.

`SmplBody` is an option through `smplx` for users who supply their own (licence-gated) model files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import pickle
import time
from pathlib import Path
from typing import Iterator, Literal, Protocol

import numpy as np
import torch

from services.humans import skeleton
from shared.errors import InputError, StageNotAvailable

log = logging.getLogger(__name__)

VertexSet = Literal["none", "subset", "full"]

# Bones that get a pose rotation. Everything else keeps its reference (rest) configuration.
ANNY_POSE_BONES: tuple[str, ...] = (
    "spine04",
    "spine02",
    "neck01",
    "head",
    "clavicle.L",
    "clavicle.R",
    "upperarm01.L",
    "upperarm01.R",
    "lowerarm01.L",
    "lowerarm01.R",
    "upperleg01.L",
    "upperleg01.R",
    "lowerleg01.L",
    "lowerleg01.R",
    "foot.L",
    "foot.R",
)
ANNY_SHAPE_NAMES: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")


def default_anny_cache_dir() -> Path:
    """`$SITCOMS3D_ANNY_CACHE_DIR`, else `$XDG_CACHE_HOME/sitcoms3d/anny` (~/.cache/sitcoms3d/anny)."""
    explicit = os.environ.get("SITCOMS3D_ANNY_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "sitcoms3d" / "anny"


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


def _homogeneous(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([rot, trans[..., None]], -1), bottom], -2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[...,3] -> [...,3,3] cross-product matrices."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape, 3)


@dataclasses.dataclass(frozen=True)
class AnnyConfig:
    cache_dir: Path | None = None  # None: default_anny_cache_dir()
    pose_bones: tuple[str, ...] = ANNY_POSE_BONES
    subset_cell_m: float = 0.045  # voxel size of the even vertex subset used by the structure term
    dtype: str = "float32"


@contextlib.contextmanager
def _anny_cache(path: Path) -> Iterator[None]:
    import anny.paths

    previous = anny.paths.get_anny_cache_path()
    anny.paths.set_anny_cache_path(path)
    try:
        yield
    finally:
        anny.paths.set_anny_cache_path(previous)


def load_anny_model(cache_dir: Path | None = None):
    """Build (first time: ~1 min, ~1.8 GB RAM, ~790 MB written to the cache) or load (~0.4 s) anny."""
    try:
        import anny
    except ImportError as exc:  # pragma: no cover - dependency is declared
        raise StageNotAvailable("the anny body model is not installed (pip install anny==0.6.2 roma)") from exc
    path = Path(cache_dir) if cache_dir is not None else default_anny_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with _anny_cache(path):
        # Plain-torch LBS: avoids importing warp (CUDA probing, kernel compilation); our own forward
        # never calls anny's skinning anyway.
        model = anny.Anny(skinning_method="lbs")
    log.info("anny model ready in %.1f s (cache %s)", time.perf_counter() - t0, path)
    return model


def _rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues with a series expansion near 0, safe for autograd at exactly zero."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)


rotvec_to_rotmat = _rotvec_to_rotmat


def rotmat_to_rotvec(rotmat: torch.Tensor) -> torch.Tensor:
    import roma

    return roma.rotmat_to_rotvec(rotmat)


def _even_subset(points: np.ndarray, cell: float) -> np.ndarray:
    """One vertex per occupied voxel (the one nearest the voxel centre): an even spatial subset."""
    keys = np.floor(points / cell).astype(np.int64)
    centres = (keys + 0.5) * cell
    dist = np.linalg.norm(points - centres, axis=1)
    order = np.lexsort((dist, keys[:, 2], keys[:, 1], keys[:, 0]))
    k_sorted = keys[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(k_sorted[1:] != k_sorted[:-1], axis=1)
    return np.sort(order[first])


class AnnyBody(torch.nn.Module):
    """The default body model (see module docstring). Build once per process and share it."""

    shape_names = ANNY_SHAPE_NAMES

    def __init__(self, config: AnnyConfig | None = None, model=None) -> None:
        super().__init__()
        import roma  # noqa: F401  (fail early: anny's kinematics need it)

        self.config = config or AnnyConfig()
        dtype = getattr(torch, self.config.dtype)
        self.dtype = dtype
        anny_model = model if model is not None else load_anny_model(self.config.cache_dir)
        anny_model = anny_model.to(dtype)
        self._anny = anny_model
        labels = list(anny_model.bone_labels)
        missing = [b for b in self.config.pose_bones if b not in labels]
        if missing:
            raise ValueError(f"anny has no bones {missing}")
        self.pose_names = tuple(self.config.pose_bones)
        self.register_buffer("_pose_bone_idx", torch.tensor([labels.index(b) for b in self.pose_names]))
        self._n_bones = len(labels)

        parents = [int(x) for x in anny_model.bone_parents]
        levels, (local, order, inverse, parent_idx) = anny_model.kinematic_chain_levels, anny_model.kinematic_chain_indices
        self._fk_levels = list(levels)
        self.register_buffer("_fk_local", local.clone())
        self.register_buffer("_fk_order", order.clone())
        self.register_buffer("_fk_inverse", inverse.clone())
        self.register_buffer("_fk_parent", parent_idx.clone())
        self.register_buffer("_pose_parent_idx", torch.tensor([parents[i] for i in self._pose_bone_idx.tolist()]))
        with torch.no_grad():
            self._build_joint_affine(anny_model)
            self._build_subtrees(parents)
            self._build_vertex_subsets(anny_model)
            self.hinges = self._find_hinges()
            self._build_height_table()

    # ---------------------------------------------------------------- construction helpers
    def _coeffs(self, shape: torch.Tensor) -> torch.Tensor:
        shape = shape.clamp(0.0, 1.0)
        empty = shape.new_zeros((shape.shape[0], 0))
        return self._anny._get_phenotype_blendshape_coefficients(shape, empty, empty)

    def _build_joint_affine(self, m) -> None:
        import anny
        from anny.skinning.skinning import dense_bone_weights

        reg = anny.KeypointsRegressor.coco(m, labels=list(skeleton.JOINT_NAMES))
        weights = reg.regression_weights.to(self.dtype)  # [23,V]
        bone_w = dense_bone_weights(m.vertex_bone_weights, m.vertex_bone_indices, self._n_bones).to(self.dtype)
        tmpl = m.template_vertices.to(self.dtype)
        blend = m.blendshapes.to(self.dtype)  # [C,V,3]
        n_c = blend.shape[0]
        a0 = torch.zeros(skeleton.NUM_JOINTS, self._n_bones, 3, dtype=self.dtype)
        ai = torch.zeros(n_c, skeleton.NUM_JOINTS, self._n_bones, 3, dtype=self.dtype)
        aw = torch.zeros(skeleton.NUM_JOINTS, self._n_bones, dtype=self.dtype)
        for k in range(skeleton.NUM_JOINTS):
            support = torch.nonzero(weights[k] != 0).squeeze(1)
            g = weights[k, support, None] * bone_w[support]  # [s,nb]
            a0[k] = g.T @ tmpl[support]
            ai[:, k] = torch.einsum("sb,csd->cbd", g, blend[:, support])
            aw[k] = g.sum(0)
        used = torch.nonzero(aw.abs().sum(0) > 0).squeeze(1)
        self.register_buffer("_joint_bones", used)
        self.register_buffer("_a0", a0[:, used].contiguous())
        self.register_buffer("_ai", ai[:, :, used].contiguous())
        self.register_buffer("_aw", aw[:, used].contiguous())

    def _build_subtrees(self, parents: list[int]) -> None:
        """[P,nj] 1 where joint-driving bone j lies in the subtree of posed bone c (c included)."""
        def ancestors(b: int) -> set[int]:
            out = {b}
            while parents[b] >= 0:
                b = parents[b]
                out.add(b)
            return out

        anc = [ancestors(j) for j in self._joint_bones.tolist()]
        sub = torch.tensor([[1.0 if c in a else 0.0 for a in anc] for c in self._pose_bone_idx.tolist()], dtype=self.dtype)
        self.register_buffer("_pose_subtree", sub)
        self.register_buffer("_pose_subtree_w", self._aw @ sub.T)  # [23,P]: weight of joint k moved by bone c

    def _build_vertex_subsets(self, m) -> None:
        tmpl = m.template_vertices.to(self.dtype)
        subset = _even_subset(tmpl.numpy().astype(np.float64), self.config.subset_cell_m)
        self.register_buffer("_subset_idx", torch.as_tensor(subset, dtype=torch.long))
        self.register_buffer("_tmpl", tmpl)
        self.register_buffer("_blend", m.blendshapes.to(self.dtype))
        self.register_buffer("_vb_idx", m.vertex_bone_indices.long())
        self.register_buffer("_vb_w", m.vertex_bone_weights.to(self.dtype))
        # Height = top of head - sole, over a few candidate vertices collected across the shape space.
        samples = [torch.full((1, 6), 0.5, dtype=self.dtype)]
        for i in range(6):
            for v in (0.0, 1.0):
                s = torch.full((1, 6), 0.5, dtype=self.dtype)
                s[0, i] = v
                samples.append(s)
        for v in (0.0, 1.0):
            samples.append(torch.full((1, 6), v, dtype=self.dtype))
        top: set[int] = set()
        bottom: set[int] = set()
        for s in samples:
            rest = self._rest_vertices(self._coeffs(s))[0]
            top.update(torch.topk(rest[:, 2], 8).indices.tolist())
            bottom.update(torch.topk(-rest[:, 2], 8).indices.tolist())
        self.register_buffer("_top_idx", torch.tensor(sorted(top)))
        self.register_buffer("_bottom_idx", torch.tensor(sorted(bottom)))
        # Gathered once: indexing the [C,V,3] blendshapes per call costs more than the product.
        for name, idx in (("subset", self._subset_idx), ("top", self._top_idx), ("bottom", self._bottom_idx)):
            self.register_buffer(f"_tmpl_{name}", tmpl[idx].contiguous())
            self.register_buffer(f"_blend_{name}", self._blend[:, idx].contiguous())
        self.register_buffer("_subset_dense_w", self._dense_weights(self._subset_idx))
        self._faces = m.faces.cpu().numpy().astype(np.int64)

    def _rest_vertices(self, coeffs: torch.Tensor, idx: torch.Tensor | None = None) -> torch.Tensor:
        if idx is None:
            return self._tmpl[None] + torch.einsum("bc,cvd->bvd", coeffs, self._blend)
        return self._tmpl[idx][None] + torch.einsum("bc,cvd->bvd", coeffs, self._blend[:, idx])

    def _rest_part(self, coeffs: torch.Tensor, name: str) -> torch.Tensor:
        tmpl, blend = getattr(self, f"_tmpl_{name}"), getattr(self, f"_blend_{name}")
        return tmpl[None] + torch.einsum("bc,cvd->bvd", coeffs, blend)

    def _dense_weights(self, idx: torch.Tensor) -> torch.Tensor:
        dense = torch.zeros(idx.numel(), self._n_bones, dtype=self.dtype)
        return dense.scatter_add_(1, self._vb_idx[idx], self._vb_w[idx])

    def _build_height_table(self) -> None:
        # Height as a function of the height slider, other sliders at 0.5 (for initialisation only).
        sliders = torch.linspace(0.0, 1.0, 21, dtype=self.dtype)
        shape = torch.full((21, 6), 0.5, dtype=self.dtype)
        shape[:, 4] = sliders
        heights = self.shape_state(shape).height
        self._height_table = (sliders.numpy().astype(np.float64), heights.numpy().astype(np.float64))

    def _find_hinges(self) -> tuple[Hinge, ...]:
        """Knees bend backwards, elbows forwards: axes from the reference-pose geometry.

        With "local-ref" the rotation axes are world-aligned at the reference pose, so the flexion axis
        of a hinge is a = normalise(d x m): d the segment below the joint, m the way it must swing
        (rotating d about a by a positive angle moves it towards m).
        """
        zero = self.zero_params(1)
        joints = self.forward(zero).joints[0]
        j = skeleton.JOINT_INDEX
        backward = torch.tensor([0.0, 1.0, 0.0], dtype=self.dtype)
        forward = -backward
        specs = [
            ("left_knee", "lowerleg01.L", "left_knee", "left_ankle", backward, 2.6),
            ("right_knee", "lowerleg01.R", "right_knee", "right_ankle", backward, 2.6),
            ("left_elbow", "lowerarm01.L", "left_elbow", "left_wrist", forward, 2.6),
            ("right_elbow", "lowerarm01.R", "right_elbow", "right_wrist", forward, 2.6),
        ]
        hinges = []
        for name, bone, top, bottom, motion, max_angle in specs:
            if bone not in self.pose_names:
                continue
            d = joints[j[bottom]] - joints[j[top]]
            d = d / d.norm()
            m = motion - (motion @ d) * d
            axis = torch.linalg.cross(d, m / m.norm())
            axis = axis / axis.norm()
            hinges.append(Hinge(name, self.pose_names.index(bone), tuple(float(x) for x in axis), max_angle))
        return tuple(hinges)

    # ---------------------------------------------------------------- interface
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

    def default_shape(self, batch: int) -> torch.Tensor:
        return torch.full((batch, self.num_shape), 0.5, dtype=self.dtype)

    def zero_params(self, batch: int) -> BodyParams:
        z = torch.zeros
        return BodyParams(
            z(batch, self.num_pose, 3, dtype=self.dtype),
            z(batch, 3, dtype=self.dtype),
            z(batch, 3, dtype=self.dtype),
            self.default_shape(batch),
        )

    def shape_state(self, shape: torch.Tensor) -> ShapeState:
        import roma

        m = self._anny
        c = self._coeffs(shape)
        heads = m.template_bone_heads[None] + torch.einsum("bc,cnd->bnd", c, m.bone_heads_blendshapes)
        mats = m.bone_template_orientation_matrices[None] + torch.einsum(
            "bc,cnij->bnij", c, m.bone_orientation_blendshapes
        )
        rot = roma.special_procrustes(mats)
        if m.root_identity_orientation:
            rot = torch.cat([torch.eye(3, dtype=rot.dtype).expand_as(rot[:, :1]), rot[:, 1:]], 1)
        poses = torch.zeros(*rot.shape[:2], 4, 4, dtype=rot.dtype)
        poses[..., :3, :3] = rot
        poses[..., :3, 3] = heads
        poses[..., 3, 3] = 1.0
        joint_affine = self._a0[None] + torch.einsum("bc,ckjd->bkjd", c, self._ai)
        rest_subset = self._rest_part(c, "subset")
        top = self._rest_part(c, "top")[..., 2].max(1).values
        bottom = self._rest_part(c, "bottom")[..., 2].min(1).values
        return ShapeState(shape, poses, joint_affine, rest_subset, top - bottom)

    def bone_transforms(self, state: ShapeState, pose: torch.Tensor) -> torch.Tensor:
        """[B,nb,4,4] skinning transforms (rest -> posed, canonical frame) for pose [B,P,3]."""
        return self._chain(state, _rotvec_to_rotmat(pose))[0]

    def _chain(self, state: ShapeState, pose_rot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(skinning transforms, posed bone poses), both [B,nb,4,4], for pose rotations [B,P,3,3].

        anny's "local-ref" forward kinematics (anny.utils.kinematics.forward_kinematic), restated on
        3x3 rotations and 3-vectors with matmul: same result, fewer temporaries on CPU. Root delta
        is the identity (global orientation and translation are applied by the caller).
        """
        batch = pose_rot.shape[0]
        state = state.expand(batch)
        rest = state.rest_bone_poses
        R, h = rest[..., :3, :3], rest[..., :3, 3]
        parent = self._fk_parent
        D = torch.eye(3, dtype=pose_rot.dtype).repeat(batch, self._n_bones, 1, 1)
        D = D.index_copy(1, self._pose_bone_idx, pose_rot)
        U = self._anny.reference_bone_orientations
        if U is None:
            U = R
            q_off = h - h[:, parent]
        else:
            U = U[None].expand(batch, -1, -1, -1)
            A = U @ R.transpose(-1, -2)
            A = torch.cat([torch.eye(3, dtype=R.dtype).expand(batch, 1, 3, 3), A[:, 1:]], 1)
            q_off = (A[:, parent] @ (h - h[:, parent])[..., None])[..., 0]
        Upt = U[:, parent].transpose(-1, -2)
        K_rot = Upt @ D @ U
        K_t = (Upt @ q_off[..., None])[..., 0]
        # Root: W_0 = [U_0^T D_0 U_0 | 0] with D_0 = I, i.e. the identity.
        rots = [torch.eye(3, dtype=R.dtype).expand(batch, 1, 3, 3)]
        trans = [R.new_zeros(batch, 1, 3)]
        order = self._fk_order
        K_rot, K_t = K_rot[:, order], K_t[:, order]
        for first, last in self._fk_levels[1:]:
            local = self._fk_local[first:last]
            pr, pt = rots[-1][:, local], trans[-1][:, local]
            rots.append(pr @ K_rot[:, first:last])
            trans.append((pr @ K_t[:, first:last, :, None])[..., 0] + pt)
        inv = self._fk_inverse
        W_rot, W_t = torch.cat(rots, 1)[:, inv], torch.cat(trans, 1)[:, inv]
        T_rot = W_rot @ R.transpose(-1, -2)
        T_t = W_t - (T_rot @ h[..., None])[..., 0]
        return _homogeneous(T_rot, T_t), _homogeneous(W_rot, W_t)

    def subset_vertices(self, state: ShapeState, pose_rot: torch.Tensor) -> torch.Tensor:
        """Canonical-frame structure-subset vertices [B,S,3] for pose rotations [B,P,3,3]."""
        transforms, _ = self._chain(state, pose_rot)
        state = state.expand(pose_rot.shape[0])
        blend = torch.einsum("vj,bjik->bvik", self._subset_dense_w, transforms[:, :, :3, :])
        return (blend[..., :3] * state.rest_subset[:, :, None, :]).sum(-1) + blend[..., 3]

    def posed_terms(self, state: ShapeState, pose_rot: torch.Tensor) -> "PosedTerms":
        """Canonical-frame joints and what their analytic pose Jacobian needs.

        Perturbing posed bone c as D_c <- exp([d]) D_c ("local-ref": D_c acts in reference axes)
        rotates c's whole subtree about its head q_c with world angular velocity G_c d, where
        G_c = Rot(W_parent) U_parent^T (U: anny's reference orientations). Joint k moves by the
        share of it carried by that subtree: dJ_k = (G_c d) x (S_kc - w_kc q_c), S_kc being the sum
        of the subtree bones' contributions to J_k and w_kc their total weight.
        """
        transforms, poses = self._chain(state, pose_rot)
        batch = pose_rot.shape[0]
        state = state.expand(batch)
        tj = transforms[:, self._joint_bones]
        contrib = torch.einsum("bjde,bkje->bkjd", tj[..., :3, :3], state.joint_affine) + tj[:, None, :, :3, 3] * self._aw[None, :, :, None]
        joints = contrib.sum(2)
        subtree_sum = torch.einsum("cj,bkjd->bkcd", self._pose_subtree, contrib)
        heads = poses[:, self._pose_bone_idx, :3, 3]
        ref = self._anny.reference_bone_orientations
        if ref is None:
            ref_parent = state.rest_bone_poses[:, self._pose_parent_idx, :3, :3]
        else:
            ref_parent = ref[self._pose_parent_idx][None].expand(batch, -1, -1, -1)
        gains = poses[:, self._pose_parent_idx, :3, :3] @ ref_parent.transpose(-1, -2)
        lever = subtree_sum - self._pose_subtree_w[None, :, :, None] * heads[:, None]
        return PosedTerms(joints, lever, gains)

    def posed(self, state: ShapeState, params: BodyParams, vertices: VertexSet = "none") -> BodyOutput:
        batch = params.batch_size
        state = state.expand(batch)
        transforms = self.bone_transforms(state, params.pose)
        tj = transforms[:, self._joint_bones]  # [B,nj,4,4]
        joints = torch.einsum("bjde,bkje->bkd", tj[..., :3, :3], state.joint_affine) + torch.einsum(
            "bjd,kj->bkd", tj[..., :3, 3], self._aw
        )
        rot = _rotvec_to_rotmat(params.orient)
        joints = joints @ rot.transpose(1, 2) + params.transl[:, None]
        verts = None
        if vertices != "none":
            if vertices == "subset":
                # Dense over bones: a matrix product is cheaper on CPU than gathering 9 transforms per vertex.
                blend = torch.einsum("vj,bjik->bvik", self._subset_dense_w, transforms[:, :, :3, :])
                verts = (blend[..., :3] * state.rest_subset[:, :, None, :]).sum(-1) + blend[..., 3]
            else:
                rest = self._rest_vertices(self._coeffs(state.shape))
                verts = self._skin(rest, transforms, self._vb_idx, self._vb_w)
            verts = verts @ rot.transpose(1, 2) + params.transl[:, None]
        return BodyOutput(joints, verts, state.height)

    @staticmethod
    def _skin(rest: torch.Tensor, transforms: torch.Tensor, bone_idx: torch.Tensor, bone_w: torch.Tensor) -> torch.Tensor:
        t = transforms[:, bone_idx]  # [B,V,k,4,4]
        moved = torch.einsum("bvkde,bve->bvkd", t[..., :3, :3], rest) + t[..., :3, 3]
        return (moved * bone_w[None, :, :, None]).sum(2)

    def forward(self, params: BodyParams, vertices: VertexSet = "none") -> BodyOutput:  # type: ignore[override]
        return self.posed(self.shape_state(params.shape), params, vertices)

    def canonical_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """Joints [B,23,3] at the reference pose, identity orientation, zero translation."""
        params = self.zero_params(shape.shape[0])
        params.shape = shape
        return self.forward(params).joints

    def shape_for_height(self, height_m: torch.Tensor) -> torch.Tensor:
        """Sliders (others at 0.5) whose rest height is `height_m` (clipped to the slider range)."""
        sliders, heights = self._height_table
        h = np.interp(np.asarray(height_m, dtype=np.float64).reshape(-1), heights, sliders)
        shape = self.default_shape(len(h))
        shape[:, 4] = torch.as_tensor(h, dtype=self.dtype)
        return shape

    def release_parameters(self, params: BodyParams, R: torch.Tensor, t: torch.Tensor) -> tuple[str, dict[str, torch.Tensor]]:
        """`anny`: root rotation and translation in that frame, the posed bones' axis-angles, the phenotype."""
        R, t = R.to(params.orient.dtype), t.to(params.orient.dtype)
        return "anny", {"global_orient": rotmat_to_rotvec(R @ _rotvec_to_rotmat(params.orient)),
                        "camera_translation": params.transl @ R.T + t,
                        "body_pose": params.pose.reshape(params.batch_size, -1), "phenotype": params.shape}

    @property
    def shape_range(self) -> tuple[float, float]:
        return (0.0, 1.0)

    def reference_anny(self):
        """The wrapped anny model (for checks and exports)."""
        return self._anny


# ----------------------------------------------------------------------------- SMPL (optional)
SMPL_NUM_VERTICES = 6890
SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hand", "right_hand",
)
# The bones anny poses, in SMPL's names; toes ("*_foot"), wrists and hands stay at rest.
SMPL_POSE_BONES: tuple[str, ...] = (
    "spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_hip", "right_hip", "left_knee", "right_knee",
    "left_ankle", "right_ankle",
)
# Skeleton joints taken from SMPL's regressed joints. Approximations: SMPL's hips are the femoral
# heads (lower and narrower than COCO's annotated hips), its shoulders the glenohumeral centres.
_SMPL_SKELETON_JOINTS: dict[str, str] = {
    name: name for name in (
        "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
        "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    )
}
# The rest are single surface vertices, smplx's keypoint vertices (smplx.vertex_ids["smplh"]).
_SMPL_SKELETON_VERTICES: dict[str, str] = {
    "nose": "nose", "left_eye": "leye", "right_eye": "reye", "left_ear": "lear", "right_ear": "rear",
    "left_big_toe": "LBigToe", "right_big_toe": "RBigToe", "left_small_toe": "LSmallToe",
    "right_small_toe": "RSmallToe", "left_heel": "LHeel", "right_heel": "RHeel",
}
# SMPL's frame (Y up, facing +Z, left +X) -> the canonical body frame shared with anny (Z up, facing -Y).
_SMPL_TO_CANONICAL = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
_SMPL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table", "f")
# What a chumpy-free SMPL pickle may reference: numpy arrays and scipy sparse matrices (J_regressor).
_SMPL_PICKLE_ALLOWED = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("scipy.sparse.csc", "csc_matrix"), ("scipy.sparse._csc", "csc_matrix"),
    ("scipy.sparse.csr", "csr_matrix"), ("scipy.sparse._csr", "csr_matrix"),
    ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"), ("__builtin__", "object"), ("builtins", "object"),
    ("_codecs", "encode"),  # how protocol-2 pickles written by Python 3 store bytes
})


class _ArraysOnlyUnpickler(pickle.Unpickler):
    """Model paths come from job options: a pickle may build arrays, never call anything else."""

    def find_class(self, module: str, name: str):
        if module.split(".")[0] == "chumpy":
            raise InputError("this SMPL .pkl holds chumpy objects: convert it to plain arrays first "
                             "(smplx's tools/clean_ch.py) or supply an .npz")
        if (module, name) not in _SMPL_PICKLE_ALLOWED:
            raise InputError(f"refusing to unpickle {module}.{name} from an SMPL model file")
        return super().find_class(module, name)


def _smpl_file(path: Path, gender: str) -> Path:
    if path.is_dir():
        for ext in ("npz", "pkl"):
            candidate = path / f"SMPL_{gender.upper()}.{ext}"
            if candidate.is_file():
                return candidate
        raise InputError(f"no SMPL_{gender.upper()}.npz or .pkl in {path} (SMPL is licensed at smpl.is.tue.mpg.de)")
    if not path.is_file():
        raise InputError(f"SMPL model file {path} not found (SMPL is licensed at smpl.is.tue.mpg.de)")
    if path.suffix not in (".npz", ".pkl"):
        raise InputError(f"SMPL model file {path}: expected .npz or .pkl")
    return path


def load_smpl_arrays(path: Path, gender: str = "neutral") -> dict[str, np.ndarray]:
    """The SMPL arrays of a model file (.npz, or a chumpy-free .pkl), or of SMPL_<GENDER>.npz|.pkl in
    a folder; shapes checked against SMPL's layout. InputError on anything else."""
    file = _smpl_file(Path(path), gender)
    try:
        if file.suffix == ".npz":
            with np.load(file, allow_pickle=False) as data:
                raw = {k: data[k] for k in data.files}
        else:
            with file.open("rb") as fh:
                raw = _ArraysOnlyUnpickler(fh, encoding="latin1").load()
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{file} is not a readable SMPL model file: {exc}") from exc
    if not isinstance(raw, dict) or any(k not in raw for k in _SMPL_KEYS):
        raise InputError(f"{file} is not an SMPL model: it needs the arrays {list(_SMPL_KEYS)}")
    arrays = {k: np.ascontiguousarray(raw[k].toarray() if hasattr(raw[k], "toarray") else raw[k]) for k in _SMPL_KEYS}
    v, j = SMPL_NUM_VERTICES, len(SMPL_JOINT_NAMES)
    expected = {"v_template": (v, 3), "shapedirs": (v, 3, None), "posedirs": (v, 3, (j - 1) * 9),
                "J_regressor": (j, v), "weights": (v, j), "kintree_table": (2, j), "f": (None, 3)}
    for key, shape in expected.items():
        got = arrays[key].shape
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise InputError(f"{file}: {key} has shape {got}, SMPL's is {tuple('*' if s is None else s for s in shape)}")
    f = arrays["f"]
    if f.dtype.kind not in "iu" or f.min() < 0 or f.max() >= v:
        raise InputError(f"{file}: faces must be vertex indices in [0, {v})")
    return arrays


@dataclasses.dataclass(frozen=True)
class SmplConfig:
    gender: Literal["neutral", "female", "male"] = "neutral"
    num_betas: int = 10
    beta_bound: float = 3.0  # |beta| past this is penalised: betas are unit-variance shape PCA coefficients
    pose_bones: tuple[str, ...] = SMPL_POSE_BONES
    subset_cell_m: float = 0.045  # as anny's: voxel size of the structure-term vertex subset


class SmplBody(torch.nn.Module):
    """SMPL through `smplx` (its linear blend skinning and keypoint vertices), for users who point at
    their own licence-gated model files.

    Same interface and frames as `AnnyBody`: shape = betas (bounded by `beta_bound`), pose = one
    axis-angle per major bone in SMPL's local joint axes (at SMPL's rest T-pose they are SMPL's Y-up,
    +Z-forward axes), global orientation about the pelvis and translation of the pelvis, in the
    canonical frame (Z up, facing -Y). No analytic pose Jacobian: the fitter uses Adam.
    """

    def __init__(self, model_path: str | Path, config: SmplConfig | None = None) -> None:
        super().__init__()
        self.config = config or SmplConfig()
        arrays = load_smpl_arrays(Path(model_path), self.config.gender)
        try:
            from smplx.vertex_ids import vertex_ids
        except ImportError as exc:
            raise StageNotAvailable("the SMPL body model needs the 'smplx' package (pip install 'sitcoms3d[smpl]')") from exc
        nb = self.config.num_betas
        if arrays["shapedirs"].shape[2] < nb:
            raise InputError(f"{model_path}: {arrays['shapedirs'].shape[2]} shape components, {nb} betas asked for")
        unknown = [b for b in self.config.pose_bones if b not in SMPL_JOINT_NAMES or b == "pelvis"]
        if unknown:
            raise ValueError(f"SMPL has no posable bones {unknown}")
        self.dtype = torch.float32
        self.pose_names = tuple(self.config.pose_bones)
        self.shape_names = tuple(f"beta{i}" for i in range(nb))
        f32 = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        # The buffers as smplx's SMPL layer lays them out (posedirs [207, V*3]); `_skin` is smplx.lbs.lbs on them.
        self.register_buffer("_v_template", f32(arrays["v_template"]))
        self.register_buffer("_shapedirs", f32(arrays["shapedirs"][:, :, :nb]))
        self.register_buffer("_posedirs", f32(arrays["posedirs"].reshape(-1, arrays["posedirs"].shape[-1]).T))
        self.register_buffer("_j_regressor", f32(arrays["J_regressor"]))
        # J_regressor applied to the template and the shape directions once: a pose evaluation gets the
        # shaped rest joints as J_t + J_dirs . betas and shapes only the vertices it skins.
        self.register_buffer("_j_template", self._j_regressor @ self._v_template)
        self.register_buffer("_j_shapedirs", torch.einsum("jv,vdl->jdl", self._j_regressor, self._shapedirs))
        self.register_buffer("_lbs_weights", f32(arrays["weights"]))
        parents = torch.as_tensor(arrays["kintree_table"][0].astype(np.int64))
        parents[0] = -1
        self.register_buffer("_parents", parents)
        self.register_buffer("_pose_joint_idx", torch.tensor([SMPL_JOINT_NAMES.index(b) for b in self.pose_names]))
        self.register_buffer("_to_canonical", torch.tensor(_SMPL_TO_CANONICAL, dtype=self.dtype))
        ids = vertex_ids["smplh"]
        vertex_names = list(_SMPL_SKELETON_VERTICES.values())
        self.register_buffer("_keypoint_vertices", torch.tensor([ids[n] for n in vertex_names]))
        n_joints = len(SMPL_JOINT_NAMES)
        table = [SMPL_JOINT_NAMES.index(_SMPL_SKELETON_JOINTS[name]) if name in _SMPL_SKELETON_JOINTS
                 else n_joints + vertex_names.index(_SMPL_SKELETON_VERTICES[name]) for name in skeleton.JOINT_NAMES]
        self.register_buffer("_skeleton_idx", torch.tensor(table))
        subset = _even_subset((arrays["v_template"] @ np.asarray(_SMPL_TO_CANONICAL).T).astype(np.float64),
                              self.config.subset_cell_m)
        self.register_buffer("_subset_idx", torch.as_tensor(subset, dtype=torch.long))
        self._faces = np.asarray(arrays["f"], dtype=np.int64)
        self.hinges = self._hinges()

    def _hinges(self) -> tuple[Hinge, ...]:
        # SMPL's rest pose is a T-pose facing +Z: knees flex about +X, the left elbow about -Y and
        # the right about +Y (the signs of SMPLify's bending prior).
        specs = (("left_knee", (1.0, 0.0, 0.0)), ("right_knee", (1.0, 0.0, 0.0)),
                 ("left_elbow", (0.0, -1.0, 0.0)), ("right_elbow", (0.0, 1.0, 0.0)))
        return tuple(Hinge(name, self.pose_names.index(name), axis, 2.6) for name, axis in specs if name in self.pose_names)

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

    def default_shape(self, batch: int) -> torch.Tensor:
        return torch.zeros(batch, self.num_shape, dtype=self.dtype)

    def zero_params(self, batch: int) -> BodyParams:
        z = torch.zeros
        return BodyParams(z(batch, self.num_pose, 3, dtype=self.dtype), z(batch, 3, dtype=self.dtype),
                          z(batch, 3, dtype=self.dtype), self.default_shape(batch))

    def _rest_vertices(self, betas: torch.Tensor) -> torch.Tensor:
        """[B,V,3] shaped rest mesh in SMPL's frame."""
        return self._v_template + torch.einsum("bl,vdl->bvd", betas, self._shapedirs)

    def shape_state(self, shape: torch.Tensor) -> ShapeState:
        # The shaped mesh is cheap to redo per pose: carry the betas and the rest height only.
        y = self._rest_vertices(shape)[..., 1]  # SMPL is Y-up
        empty = shape.new_zeros(shape.shape[0], 0)
        return ShapeState(shape, empty, empty, empty, y.amax(1) - y.amin(1))

    def _skin(self, betas: torch.Tensor, pose_rot: torch.Tensor, idx: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """smplx.lbs.lbs restricted to the vertices `idx` (None: all): posed joints [B,24,3], vertices [B,n,3]
        (SMPL's frame, pelvis where SMPL puts it). Skinning only the keypoint vertices is what makes a
        joints-only evaluation cheap."""
        from smplx.lbs import batch_rigid_transform

        batch = pose_rot.shape[0]
        full = torch.eye(3, dtype=pose_rot.dtype).repeat(batch, len(SMPL_JOINT_NAMES), 1, 1)
        full = full.index_copy(1, self._pose_joint_idx, pose_rot)
        rest_joints = self._j_template + torch.einsum("bl,jdl->bjd", betas, self._j_shapedirs)
        joints, transforms = batch_rigid_transform(full, rest_joints, self._parents, dtype=pose_rot.dtype)
        take = (lambda a: a) if idx is None else (lambda a: a[idx])  # noqa: E731
        shaped = take(self._v_template) + torch.einsum("bl,vdl->bvd", betas, take(self._shapedirs))
        pose_feature = (full[:, 1:] - torch.eye(3, dtype=pose_rot.dtype)).reshape(batch, -1)  # [B,207]
        posedirs = self._posedirs.reshape(pose_feature.shape[1], -1, 3)  # [207,V,3]
        posed = shaped + torch.einsum("bp,pvd->bvd", pose_feature, posedirs if idx is None else posedirs[:, idx])
        T = (take(self._lbs_weights) @ transforms.reshape(batch, -1, 16)).reshape(batch, -1, 4, 4)
        verts = (T[..., :3, :3] @ posed[..., None])[..., 0] + T[..., :3, 3]
        return joints, verts

    def _canonical(self, betas: torch.Tensor, pose_rot: torch.Tensor, vertices: VertexSet) -> tuple[torch.Tensor, torch.Tensor]:
        """(skeleton joints [B,23,3], vertices [B,n,3] of `vertices`: none gives [B,0,3]) in the canonical
        frame, pelvis at the origin."""
        n_key = self._keypoint_vertices.numel()
        idx = {"none": self._keypoint_vertices, "subset": torch.cat([self._keypoint_vertices, self._subset_idx]),
               "full": None}[vertices]
        joints, verts = self._skin(betas, pose_rot, idx)
        key = verts[:, self._keypoint_vertices] if idx is None else verts[:, :n_key]
        chosen = verts if vertices == "full" else verts[:, n_key:]
        # Without a global rotation the pelvis stays at its shaped rest position.
        pelvis = joints[:, :1]
        points = torch.cat([joints, key], 1)[:, self._skeleton_idx]
        rot = self._to_canonical.T
        return (points - pelvis) @ rot, (chosen - pelvis) @ rot

    def posed(self, state: ShapeState, params: BodyParams, vertices: VertexSet = "none") -> BodyOutput:
        batch = params.batch_size
        state = state.expand(batch)
        joints, verts = self._canonical(state.shape, _rotvec_to_rotmat(params.pose), vertices)
        rot = _rotvec_to_rotmat(params.orient).transpose(1, 2)
        joints = joints @ rot + params.transl[:, None]
        out_verts = None if vertices == "none" else verts @ rot + params.transl[:, None]
        return BodyOutput(joints, out_verts, state.height)

    def forward(self, params: BodyParams, vertices: VertexSet = "none") -> BodyOutput:  # type: ignore[override]
        return self.posed(self.shape_state(params.shape), params, vertices)

    def smpl_parameters(self, params: BodyParams, R: torch.Tensor, t: torch.Tensor) -> dict[str, torch.Tensor]:
        """The same bodies as SMPL's own parameters (smplx.SMPL's global_orient, body_pose [B,69], betas,
        transl), expressed in the frame x' = R x + t of our world (the camera frame, for the release).

        SMPL poses its mesh as g (p - J0) + J0 + transl (J0: the shaped rest pelvis, native Y-up axes);
        ours is orient C (p - J0) + transl with C the native-to-canonical rotation.
        """
        params, R, t = params.to(self.dtype), R.to(self.dtype), t.to(self.dtype)
        j0 = self._j_template[0] + params.shape @ self._j_shapedirs[0].T
        orient = R @ _rotvec_to_rotmat(params.orient) @ self._to_canonical
        body_pose = params.pose.new_zeros(params.batch_size, len(SMPL_JOINT_NAMES) - 1, 3)
        body_pose[:, self._pose_joint_idx - 1] = params.pose
        return {"global_orient": rotmat_to_rotvec(orient), "body_pose": body_pose.reshape(params.batch_size, -1),
                "betas": params.shape, "transl": params.transl @ R.T + t - j0}

    def release_parameters(self, params: BodyParams, R: torch.Tensor, t: torch.Tensor) -> tuple[str, dict[str, torch.Tensor]]:
        """`smpl`, as the release has it: smplx.SMPL's parameters in that frame, `transl` as `camera_translation`."""
        p = self.smpl_parameters(params, R, t)
        return "smpl", {"global_orient": p["global_orient"], "camera_translation": p["transl"],
                        "body_pose": p["body_pose"], "betas": p["betas"]}

    def subset_vertices(self, state: ShapeState, pose_rot: torch.Tensor) -> torch.Tensor:
        """Canonical-frame structure-subset vertices [B,S,3] for pose rotations [B,P,3,3]."""
        state = state.expand(pose_rot.shape[0])
        return self._canonical(state.shape, pose_rot, "subset")[1]

    def canonical_joints(self, shape: torch.Tensor) -> torch.Tensor:
        """Joints [B,23,3] at the rest pose, identity orientation, zero translation."""
        params = self.zero_params(shape.shape[0])
        params.shape = shape
        return self.forward(params).joints

    def shape_for_height(self, height_m: torch.Tensor) -> torch.Tensor:
        """Smallest-norm betas (within the bounds) whose rest height is `height_m`.

        Height (top minus bottom vertex) is piecewise linear in the betas: a few Newton steps along
        its gradient, the difference of the extreme vertices' shape directions.
        """
        target = torch.as_tensor(np.asarray(height_m, dtype=np.float64).reshape(-1), dtype=self.dtype)
        betas = self.default_shape(len(target))
        up = self._shapedirs[:, 1, :]  # [V,nb]
        for _ in range(5):
            y = self._rest_vertices(betas)[..., 1]
            top, bottom = y.argmax(1), y.argmin(1)
            grad = up[top] - up[bottom]
            step = (target - (y.amax(1) - y.amin(1))) / (grad * grad).sum(-1).clamp(min=1e-12)
            betas = (betas + step[:, None] * grad).clamp(-self.config.beta_bound, self.config.beta_bound)
        return betas

    @property
    def shape_range(self) -> tuple[float, float]:
        return (-self.config.beta_bound, self.config.beta_bound)
