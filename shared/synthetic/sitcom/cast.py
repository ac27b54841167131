"""The actors: anny bodies with a phenotype, clothing and skin colours, posed standing, walking or seated,
turning their heads towards a gaze target.

Poses use `AnnyBody`'s parameters (services/humans/body/anny.py): one axis-angle per major bone in anny's
"local-ref" axes (world-aligned at the reference A-pose), a root orientation (a yaw about +Z here) and a root
translation. The canonical body faces -Y, its left is +X, Z is up; a body with yaw psi faces
(sin psi, -cos psi, 0)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import scipy.sparse
import torch
from scipy.spatial.transform import Rotation

from services.humans import skeleton
from services.humans.body.anny import AnnyBody

BONE = {name: i for i, name in enumerate(("spine04", "spine02", "neck01", "head", "clavicle.L", "clavicle.R",
                                          "upperarm01.L", "upperarm01.R", "lowerarm01.L", "lowerarm01.R",
                                          "upperleg01.L", "upperleg01.R", "lowerleg01.L", "lowerleg01.R",
                                          "foot.L", "foot.R"))}
ARMS_DOWN_RAD = 0.62  # from anny's A-pose to arms hanging at the sides (about +Y for the left arm)
HIPS = (skeleton.JOINT_INDEX["left_hip"], skeleton.JOINT_INDEX["right_hip"])
EYES = (skeleton.JOINT_INDEX["left_eye"], skeleton.JOINT_INDEX["right_eye"])
HEAD_YAW_LIMIT = np.radians(75.0)
HEAD_PITCH_LIMIT = np.radians(35.0)
PARTS = ("skin", "hair", "shirt", "trousers", "shoes", "eyes")
SKIN_TONES = np.array([[238, 206, 179], [224, 172, 138], [198, 134, 96], [141, 85, 56], [96, 60, 40]], float)
HAIR_COLOURS = np.array([[30, 22, 18], [70, 45, 25], [150, 110, 60], [200, 170, 110], [120, 120, 120]], float)


@dataclasses.dataclass(frozen=True)
class Actor:
    actor_id: int
    name: str
    phenotype: np.ndarray  # [6] anny sliders (gender, age, muscle, weight, height, proportions)
    height_m: float  # standing height of the rest mesh (AnnyBody's measure)
    colours: dict[str, tuple[float, float, float]]  # part -> RGB 0..255
    long_sleeves: bool
    seated: bool  # sits on the sofa for the whole episode


@dataclasses.dataclass(frozen=True)
class PosedActor:
    """One actor at one instant, world coordinates (metres)."""

    actor: Actor
    orient: np.ndarray  # [3] axis-angle of the root
    transl: np.ndarray  # [3] root translation
    pose: np.ndarray  # [16,3] axis-angles (BONE order)
    vertices: np.ndarray  # [V,3]
    joints: np.ndarray  # [23,3] in JOINT_NAMES order
    head: np.ndarray  # [3] midpoint of the eyes
    gaze: np.ndarray  # [3] unit: the head bone's forward axis

    @property
    def pelvis(self) -> np.ndarray:
        return self.joints[list(HIPS)].mean(0)


def _rotvec(m: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(m).as_rotvec()


def _rx(a: float) -> np.ndarray:
    return Rotation.from_rotvec([a, 0.0, 0.0]).as_matrix()


def _ry(a: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, a, 0.0]).as_matrix()


def _rz(a: float) -> np.ndarray:
    return Rotation.from_rotvec([0.0, 0.0, a]).as_matrix()


def facing(yaw: float) -> np.ndarray:
    return np.array([np.sin(yaw), -np.cos(yaw), 0.0])


def yaw_towards(direction: np.ndarray) -> float:
    return float(np.arctan2(direction[0], -direction[1]))


class Cast:
    """Builds and poses the episode's actors on one AnnyBody (build it once per process)."""

    def __init__(self, body: AnnyBody) -> None:
        self.body = body
        m = body.reference_anny()
        labels = list(m.bone_labels)
        self._head_bone = labels.index("head")
        self.faces = body.faces
        self.part_of_vertex = self._vertex_parts(m, labels)
        self._states: dict[int, tuple] = {}  # actor id -> (ShapeState, rest vertices [V,3])
        idx, w = m.vertex_bone_indices.numpy().astype(np.int64), m.vertex_bone_weights.double().numpy()
        rows = np.repeat(np.arange(len(idx)), idx.shape[1])
        self._skin_weights = scipy.sparse.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(len(idx), len(labels)))

    # ------------------------------------------------------------------ casting
    def _vertex_parts(self, m, labels: list[str]) -> np.ndarray:
        """Per vertex, an index into PARTS ("shirt" may become skin on the forearms: see vertex_colours)."""
        idx = m.vertex_bone_indices.numpy()
        w = m.vertex_bone_weights.numpy()
        dominant = [labels[i] for i in idx[np.arange(len(idx)), w.argmax(1)]]
        rest = m.template_vertices.numpy()
        eye_z = rest[[i for i, d in enumerate(dominant) if d.startswith("eye")], 2].mean()
        parts = np.empty(len(dominant), np.int64)
        for i, bone in enumerate(dominant):
            if bone.startswith("eye"):
                part = "eyes"
            elif bone.startswith(("head", "neck")) or bone in ("jaw", "tongue"):
                top = rest[i, 2] > eye_z + 0.035 or (rest[i, 1] > 0.02 and rest[i, 2] > eye_z - 0.06)
                part = "hair" if bone == "head" and top else "skin"
            elif bone.startswith(("wrist", "finger", "metacarpal", "thumb")):
                part = "skin"
            elif bone.startswith(("foot", "toe")):
                part = "shoes"
            elif bone.startswith(("root", "pelvis", "upperleg", "lowerleg")):
                part = "trousers"
            elif bone.startswith("lowerarm"):
                part = "forearm"
            else:
                part = "shirt"
            parts[i] = PARTS.index(part) if part != "forearm" else -1
        return parts

    def height_of(self, phenotype: np.ndarray) -> float:
        shape = torch.as_tensor(phenotype[None], dtype=self.body.dtype)
        return float(self.body.shape_state(shape).height[0])

    def phenotype_for(self, height_m: float, others: np.ndarray) -> np.ndarray:
        """The height slider giving `height_m` with the other five sliders fixed (monotone: interpolated)."""
        sliders = np.linspace(0.0, 1.0, 41)
        shape = np.repeat(others[None], len(sliders), 0)
        shape[:, 4] = sliders
        heights = self.body.shape_state(torch.as_tensor(shape, dtype=self.body.dtype)).height.numpy()
        out = others.copy()
        out[4] = float(np.interp(height_m, heights, sliders))
        return out

    def cast(self, n: int, height_range: tuple[float, float], rng: np.random.Generator) -> list[Actor]:
        heights = rng.permutation(np.linspace(*height_range, n) + rng.uniform(-0.02, 0.02, n))
        heights = np.clip(heights, *height_range)
        # shirt hues spread round the colour wheel: two actors never wear the same colour
        hues = (rng.uniform(0, 180) + np.arange(n) * 180 / n + rng.uniform(-10, 10, n)) % 180
        actors = []
        for k in range(n):
            gender = float(rng.choice([rng.uniform(0.0, 0.3), rng.uniform(0.7, 1.0)]))
            others = np.array([gender, rng.uniform(0.35, 0.6), rng.uniform(0.3, 0.7), rng.uniform(0.2, 0.8), 0.5,
                               rng.uniform(0.3, 0.7)])
            phenotype = self.phenotype_for(float(heights[k]), others)
            hsv = np.uint8([[[hues[k], rng.uniform(120, 230), rng.uniform(110, 230)]]])
            shirt = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(float)
            colours = {
                "skin": tuple(SKIN_TONES[rng.integers(len(SKIN_TONES))] * rng.uniform(0.95, 1.05)),
                "hair": tuple(HAIR_COLOURS[rng.integers(len(HAIR_COLOURS))]),
                "shirt": tuple(shirt),
                "trousers": tuple(rng.uniform(20, 110, 3)),
                "shoes": tuple(rng.uniform(10, 60, 3)),
                "eyes": (25.0, 20.0, 20.0),
            }
            actors.append(Actor(actor_id=k, name=f"actor_{k}", phenotype=phenotype,
                                height_m=self.height_of(phenotype),
                                colours={p: tuple(float(np.clip(v, 0, 255)) for v in c) for p, c in colours.items()},
                                long_sleeves=bool(rng.random() < 0.5), seated=k == 0))
        return actors

    def vertex_colours(self, actor: Actor, seed: int) -> np.ndarray:
        """[V,3] float RGB: the part colours with a little per-vertex variation (cloth, skin)."""
        table = np.array([actor.colours[p] for p in PARTS])
        forearm = PARTS.index("shirt" if actor.long_sleeves else "skin")
        parts = np.where(self.part_of_vertex < 0, forearm, self.part_of_vertex)
        noise = np.random.default_rng([seed, actor.actor_id]).uniform(0.9, 1.1, (len(parts), 1))
        return np.clip(table[parts] * noise, 0, 255)

    # ------------------------------------------------------------------ posing
    @staticmethod
    def base_pose(walk_phase: float | None = None, seated: bool = False, arm_swing: float = 0.0) -> np.ndarray:
        """[16,3] axis-angles: arms at the sides; a walking cycle at `walk_phase` (radians); or seated."""
        pose = np.zeros((16, 3))
        swing_l, swing_r = 0.0, 0.0
        if seated:
            for side in "LR":
                pose[BONE[f"upperleg01.{side}"]] = [-1.5, 0.0, 0.0]
                pose[BONE[f"lowerleg01.{side}"]] = [1.45, 0.0, 0.0]
            pose[BONE["lowerarm01.L"]] = _rotvec(_rx(-0.9))
            pose[BONE["lowerarm01.R"]] = _rotvec(_rx(-0.9))
            swing_l = swing_r = -0.35
        elif walk_phase is not None:
            s = np.sin(walk_phase)
            for side, sign in (("L", 1.0), ("R", -1.0)):
                hip = -0.38 * sign * s  # negative: thigh forward
                knee = 0.55 * max(0.0, np.sin(walk_phase * sign + (0.0 if sign > 0 else np.pi) + 1.2))
                pose[BONE[f"upperleg01.{side}"]] = [hip, 0.0, 0.0]
                pose[BONE[f"lowerleg01.{side}"]] = [knee, 0.0, 0.0]
            swing_l, swing_r = 0.3 * s, -0.3 * s  # arms swing against the legs
        swing_l += arm_swing
        swing_r += arm_swing
        pose[BONE["upperarm01.L"]] = _rotvec(_rx(swing_l) @ _ry(ARMS_DOWN_RAD))
        pose[BONE["upperarm01.R"]] = _rotvec(_rx(swing_r) @ _ry(-ARMS_DOWN_RAD))
        return pose

    def _forward(self, actor: Actor, yaw: float, transl: np.ndarray, pose: np.ndarray, vertices: bool
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Joints [23,3], vertices [V,3] or None, head-bone rotation (world) for a root at `transl`."""
        b = self.body
        params = b.zero_params(1)
        params.shape = torch.as_tensor(actor.phenotype[None], dtype=b.dtype)
        params.pose = torch.as_tensor(pose[None], dtype=b.dtype)
        params.orient = torch.tensor([[0.0, 0.0, yaw]], dtype=b.dtype)
        params.transl = torch.as_tensor(transl[None], dtype=b.dtype)
        with torch.no_grad():
            if actor.actor_id not in self._states:
                state = b.shape_state(params.shape)
                rest = b._rest_vertices(b._coeffs(params.shape))[0].double().numpy()
                self._states[actor.actor_id] = (state, rest)
            state, rest = self._states[actor.actor_id]
            joints = b.posed(state, params).joints[0].double().numpy()
            transforms = b.bone_transforms(state, params.pose)[0].double().numpy()
        world = _rz(yaw)
        verts = None
        if vertices:  # linear blend skinning as one sparse product: much faster on CPU than gathering 9 transforms a vertex
            blend = (self._skin_weights @ transforms[:, :3, :].reshape(len(transforms), 12)).reshape(-1, 3, 4)
            verts = (np.einsum("vij,vj->vi", blend[:, :, :3], rest) + blend[:, :, 3]) @ world.T + transl
        return joints, verts, world @ transforms[self._head_bone, :3, :3]

    def pose(self, actor: Actor, position: np.ndarray, yaw: float, pose: np.ndarray, look_at: np.ndarray | None,
             support_z: float = 0.0, seat_z: float | None = None) -> PosedActor:
        """The actor with root over floor point `position` (x, y), body yaw `yaw`, base `pose`, head turned
        towards `look_at` (world point) within the neck's limits; feet on `support_z`, or (seated) the hips'
        back on a seat at `seat_z`."""
        pose = pose.copy()
        transl = np.array([position[0], position[1], 0.0])
        # the head's turn moves neither the feet nor the hips: place the body first, then aim the head
        joints, verts, head_rot = self._forward(actor, yaw, transl, pose, vertices=seat_z is None)
        if seat_z is not None:
            transl[2] = seat_z + 0.09 - joints[list(HIPS), 2].mean()
        else:
            transl[2] = support_z - verts[:, 2].min()
        joints, _, head_rot = self._forward(actor, yaw, transl, pose, vertices=False)
        if look_at is not None:
            head_yaw, head_pitch = 0.0, 0.0
            for _ in range(3):  # aim, look where the head really points, correct
                want = _rz(yaw).T @ (look_at - joints[list(EYES)].mean(0))  # body frame
                gaze = _rz(yaw).T @ head_rot @ np.array([0.0, -1.0, 0.0])
                d_yaw = (yaw_towards(want) - yaw_towards(gaze) + np.pi) % (2 * np.pi) - np.pi
                # positive rotation about +X tips the face down
                d_pitch = np.arctan2(-want[2], np.hypot(*want[:2])) - np.arctan2(-gaze[2], np.hypot(*gaze[:2]))
                head_yaw = float(np.clip(head_yaw + d_yaw, -HEAD_YAW_LIMIT, HEAD_YAW_LIMIT))
                head_pitch = float(np.clip(head_pitch + d_pitch, -HEAD_PITCH_LIMIT, HEAD_PITCH_LIMIT))
                pose[BONE["neck01"]] = _rotvec(_rz(0.4 * head_yaw) @ _rx(0.4 * head_pitch))
                pose[BONE["head"]] = _rotvec(_rz(0.6 * head_yaw) @ _rx(0.6 * head_pitch))
                joints, _, head_rot = self._forward(actor, yaw, transl, pose, vertices=False)
        joints, verts, head_rot = self._forward(actor, yaw, transl, pose, vertices=True)
        head = joints[list(EYES)].mean(0)
        gaze = head_rot @ np.array([0.0, -1.0, 0.0])
        return PosedActor(actor=actor, orient=np.array([0.0, 0.0, yaw]), transl=transl, pose=pose, vertices=verts,
                          joints=joints, head=head, gaze=gaze / np.linalg.norm(gaze))
