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
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import gzip
import logging
import os
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.interface import BodyCounts, BodyOutput, BodyParams, Hinge, PosedTerms, ShapeState, VertexSet
from services.humans.body.so3 import homogeneous, rotmat_to_rotvec, rotvec_to_rotmat
from shared.errors import StageNotAvailable

log = logging.getLogger(__name__)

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


@contextlib.contextmanager
def _build_lock(path: Path) -> Iterator[None]:
    """One process at a time builds or reads the cache: two workers (or test processes) starting together on a
    clean machine would otherwise both write it."""
    with open(path / ".build.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _target_offsets(text: str, vertices_count: int, world_transformation, dtype: torch.dtype) -> torch.Tensor:
    """A MakeHuman target ("id dx dy dz" lines, decimetres) as a dense [V,3] offset in anny's world frame.
    What anny's own readers return, bit for bit (the same correctly rounded float parsing, the last line of a
    repeated id winning, the same per-row transform), parsed in one numpy call instead of a torch tensor per
    line: those readers were ~80 % of anny's first build."""
    lines = sum(1 for line in text.splitlines() if line.strip())
    values = np.fromstring(text, dtype=np.float64, sep=" ")
    if values.size != 4 * lines:  # fromstring stops at text that is not a number; every line is "id dx dy dz"
        raise ValueError(f"a target's {lines} lines did not read as 'id dx dy dz' ({values.size} numbers)")
    rows = values.reshape(-1, 4)
    ids = rows[:, 0].astype(np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= vertices_count or np.any(ids != rows[:, 0])):
        raise ValueError(f"a target names vertex ids outside 0..{vertices_count - 1}")
    last = len(ids) - 1 - np.unique(ids[::-1], return_index=True)[1]
    offsets = torch.zeros((vertices_count, 3), dtype=dtype)
    # The transform on the listed rows only (a zero row maps to +0 either way): it was the dense tensor's
    # batched 3x3 product per vertex, ~15 ms per target.
    offsets[torch.from_numpy(ids[last])] = world_transformation.apply(torch.from_numpy(rows[last, 1:]).to(dtype))
    return offsets


def _read_gz_target(filename, vertices_count, world_transformation, dtype):
    with gzip.open(filename, "rt") as fh:
        return _target_offsets(fh.read(), vertices_count, world_transformation, dtype)


def _read_plain_target(filename, vertices_count, world_transformation, dtype):
    lines = Path(filename).read_text().splitlines()
    text = "\n".join(line for line in lines if not line.strip().startswith("#"))
    return _target_offsets(text, vertices_count, world_transformation, dtype)


@contextlib.contextmanager
def _fast_target_readers() -> Iterator[None]:
    """Swaps anny's per-line target readers for `_target_offsets` while a model is built (restored after)."""
    from anny.models import facial_actions, full_model

    previous = full_model.load_blend_shape, facial_actions.load_plain_target
    full_model.load_blend_shape, facial_actions.load_plain_target = _read_gz_target, _read_plain_target
    try:
        yield
    finally:
        full_model.load_blend_shape, facial_actions.load_plain_target = previous


def load_anny_model(cache_dir: Path | None = None):
    """Build (first time: ~30 s, ~1.8 GB RAM, ~790 MB written to the cache) or load (~0.4 s) anny."""
    try:
        import anny
    except ImportError as exc:  # pragma: no cover - dependency is declared
        raise StageNotAvailable("the anny body model is not installed (pip install anny==0.6.2 roma)") from exc
    path = Path(cache_dir) if cache_dir is not None else default_anny_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with _build_lock(path), _anny_cache(path), _fast_target_readers():
        # Plain-torch LBS: avoids importing warp (CUDA probing, kernel compilation); our own forward
        # never calls anny's skinning anyway.
        model = anny.Anny(skinning_method="lbs")
    log.info("anny model ready in %.1f s (cache %s)", time.perf_counter() - t0, path)
    return model


def even_subset(points: np.ndarray, cell: float) -> np.ndarray:
    """One vertex per occupied voxel (the one nearest the voxel centre): an even spatial subset."""
    keys = np.floor(points / cell).astype(np.int64)
    centres = (keys + 0.5) * cell
    dist = np.linalg.norm(points - centres, axis=1)
    order = np.lexsort((dist, keys[:, 2], keys[:, 1], keys[:, 0]))
    k_sorted = keys[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(k_sorted[1:] != k_sorted[:-1], axis=1)
    return np.sort(order[first])


class AnnyBody(BodyCounts, torch.nn.Module):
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
        subset = even_subset(tmpl.numpy().astype(np.float64), self.config.subset_cell_m)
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
        return self._chain(state, rotvec_to_rotmat(pose))[0]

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
        return homogeneous(T_rot, T_t), homogeneous(W_rot, W_t)

    def bone_rotation(self, state: ShapeState, pose: torch.Tensor, bone: str) -> torch.Tensor:
        """[B,3,3] the skinning rotation (rest -> posed, canonical frame) of one bone for pose [B,P,3]: the rotation
        block of `bone_transforms(...)[:, bone]`, chained over that bone's ancestors only (the gaze of thousands of
        fits needs the head alone)."""
        labels = list(self._anny.bone_labels)
        parents = [int(p) for p in self._anny.bone_parents]
        chain, b = [], labels.index(bone)
        while b >= 0:
            chain.append(b)
            b = parents[b]
        chain.reverse()
        batch = pose.shape[0]
        state = state.expand(batch)
        R = state.rest_bone_poses[..., :3, :3]
        U = self._anny.reference_bone_orientations
        U = R if U is None else U[None].expand(batch, -1, -1, -1)
        posed = {int(j): k for k, j in enumerate(self._pose_bone_idx.tolist())}
        pose_rot = rotvec_to_rotmat(pose)
        W = torch.eye(3, dtype=pose.dtype).expand(batch, 3, 3)  # the root's posed frame is the identity
        for b in chain[1:]:
            K = U[:, parents[b]].transpose(-1, -2)
            if b in posed:
                K = K @ pose_rot[:, posed[b]]
            W = W @ K @ U[:, b]
        return W @ R[:, chain[-1]].transpose(-1, -2)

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
        rot = rotvec_to_rotmat(params.orient)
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
        return "anny", {"global_orient": rotmat_to_rotvec(R @ rotvec_to_rotmat(params.orient)),
                        "camera_translation": params.transl @ R.T + t,
                        "body_pose": params.pose.reshape(params.batch_size, -1), "phenotype": params.shape}

    @property
    def shape_range(self) -> tuple[float, float]:
        return (0.0, 1.0)

    def reference_anny(self):
        """The wrapped anny model (for checks and exports)."""
        return self._anny

