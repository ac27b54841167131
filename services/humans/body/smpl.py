"""`SmplBody`: SMPL through `smplx` for users who supply their own (licence-gated) model files, behind the same
interface as anny (services/humans/body/interface.py)."""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.anny import even_subset
from services.humans.body.interface import BodyCounts, BodyOutput, BodyParams, Hinge, ShapeState, VertexSet
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from shared.errors import InputError, StageNotAvailable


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


class SmplBody(BodyCounts, torch.nn.Module):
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
        subset = even_subset((arrays["v_template"] @ np.asarray(_SMPL_TO_CANONICAL).T).astype(np.float64),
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
        joints, verts = self._canonical(state.shape, rotvec_to_rotmat(params.pose), vertices)
        rot = rotvec_to_rotmat(params.orient).transpose(1, 2)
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
        orient = R @ rotvec_to_rotmat(params.orient) @ self._to_canonical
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
