"""Settings of the fitter and of the fits built on it (multi-shot, monocular, E_structure). Plain pydantic,
no torch: the API validates options with these before a job runs."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from services.humans import skeleton
from shared.stage_contract import StrictModel, deep_merge


class PriorConfig(StrictModel):
    height_mean_m: float = 1.72  # 1.5-1.95 m is mean +- 2 std
    height_std_m: float = Field(0.1125, gt=0.0)
    hinge_off_axis_weight: float = 1.0  # a hinge rotating about another axis (knee twist/side bend)


Free = Literal["root", "pose", "shape"]


class FitStage(StrictModel):
    iters: int = Field(ge=0)
    free: tuple[Free, ...] = ("root", "pose", "shape")
    lr: float = Field(0.03, gt=0.0)  # Adam only
    structure: bool = True  # E_structure in this stage (when the problem has a structure term)


class FitWeights(StrictModel):
    reproj: float = 1.0
    reproj_unit: float = Field(0.01, gt=0.0)  # residuals in units of this fraction of the person's size
    reproj_gm_sigma: float = Field(0.1, gt=0.0)  # Geman-McClure scale, fraction of the person's size
    glob: float = 1.0
    glob_unit_m: float = Field(0.02, gt=0.0)
    pose_l2: float = 0.02
    limits: float = 5.0
    shape_bounds: float = 100.0
    height: float = 0.01
    shape_l2: float = 0.05
    structure: float = 0.0
    behind_camera: float = 100.0
    # Ground contact (terms.Support): the lowest joint on the support surface below it, in units
    # of support_unit_m, Geman-McClure with scale support_sigma_m (a jump or a foot on a rung costs at
    # most support_sigma^2); joints sunk below their support cost support_penetration per unit squared.
    support: float = 0.0
    support_unit_m: float = Field(0.02, gt=0.0)
    support_sigma_m: float = Field(0.15, gt=0.0)
    support_penetration: float = Field(1.0, ge=0.0)


class FitConfig(StrictModel):
    stages: tuple[FitStage, ...] = (FitStage(iters=8, free=("root",)), FitStage(iters=30))
    solver: Literal["lm", "adam"] = "lm"
    weights: FitWeights = Field(default_factory=FitWeights)
    prior: PriorConfig = Field(default_factory=PriorConfig)
    min_depth_m: float = Field(0.1, gt=0.0)
    lm_damping: float = Field(1e-3, gt=0.0)  # initial Marquardt lambda
    lm_tolerance: float = Field(1e-3, ge=0.0)  # stop when no component improves by this relative amount
    # The shape Jacobian (forward-mode AD over the sliders) dominates an iteration's cost and changes
    # slowly: refresh it every k iterations, reuse it in between (accept/reject keeps LM monotone).
    shape_jacobian_every: int = Field(4, ge=1)

    def refined_with_structure(self, weight: float, iters: int) -> FitConfig:
        """These stages without E_structure, then a last one of `iters` with it at `weight`: switched on from the start
        it can trap the first (root-only) iterations in a worse minimum (seen on pose2sim: feet grazing the blurred
        floor)."""
        stages = tuple(st.model_copy(update={"structure": False}) for st in self.stages) + (FitStage(iters=iters),)
        return self.model_copy(update={"weights": self.weights.model_copy(update={"structure": weight}), "stages": stages})


class StructureConfig(StrictModel):
    step_m: float = Field(0.02, gt=0.0)  # opacity step length
    rho_vertices: float = Field(20.0, gt=0.0)  # Geman-McClure scale, in vertices fully inside matter
    blur_voxels: float = Field(1.0, ge=0.0)  # Gaussian blur of the opacity grid (std, voxels); 0 = none


class SupportConfig(StrictModel):
    """Support surfaces (support.py) and how the monocular fit uses them."""

    tolerance_m: float = Field(0.1, ge=0.0)  # a top this far above a joint still supports it
    floor_bin_m: float = Field(0.03, gt=0.0)  # a point this close to a plane lies on it
    floor_min_fraction: float = Field(0.05, gt=0.0, le=1.0)  # of the points (or tops) on the floor plane
    min_points: int = Field(20, ge=3)
    # The cameras' mean image-up tilts from gravity by their mean pitch: the floor's normal may be this far off.
    max_tilt_deg: float = Field(25.0, ge=0.0, le=89.0)
    ransac_iters: int = Field(300, ge=1)
    # density grid
    step_m: float = Field(0.02, gt=0.0)  # opacity step (as StructureConfig)
    occupied_opacity: float = Field(0.5, gt=0.0, lt=1.0)
    clearance_m: float = Field(0.5, gt=0.0)  # free space above matter that makes it a top
    # How tops of matter are found: "voxels", where one step_m step inside a voxel is opaque beyond occupied_opacity
    # (a density scale a depth-supervised NeRF's thin surfaces do not reach: no floor found on the default demo);
    # "rays", where a ray cast straight down from the lowest camera's height first reaches occupied_opacity: one top
    # per column (no floor under a table), none within clearance_m under the lowest camera. Default demo with the
    # NeRF depth loss, humans reruns scored by bench/sitcom/rescore.py: no floor found by voxels, monocular pelvis
    # top-down 15.1 cm; by rays 21.7 cm (the grid without the depth loss, by voxels: 22.2 cm). A one-off split by
    # the truth's action: standing 16.2 -> 6.5 cm, seated 9.4 -> 43.6 cm; the floor 1.35 m under the lowest camera
    # (truth about 1.37), on the grid without the depth loss 0.93 m (in its fog): opt-in.
    tops: Literal["voxels", "rays"] = "voxels"
    cell_m: float = Field(0.1, gt=0.0)  # horizontal cell of the raised-top map
    min_raise_m: float = Field(0.1, ge=0.0)  # tops lower than this above the floor are the floor
    max_tops_per_cell: int = Field(4, ge=1)
    # A seen foot whose floor point the grid's matter hides from the camera (opacity along the sight line over
    # hide_opacity, stopped hide_margin_m short of the point) is no ground contact: BlazePose guesses hidden feet.
    hide_feet: bool = True
    hide_opacity: float = Field(0.5, gt=0.0, lt=1.0)
    hide_margin_m: float = Field(0.15, ge=0.0)
    # Gravity from level cameras (conventions.level_camera_up: perpendicular to every camera's right axis) and the
    # density grid's floor normal to it, at this quantile of its densest layer of tops (support._level_floor: fog lies
    # on a floor, never under it). False: the cameras' mean image up and a plane fitted to the tops (the old rule).
    level_floor: bool = True
    floor_quantile: float = Field(0.1, ge=0.0, le=0.5)
    # A fuzzy floor's fog slab (support._level_floor, level cameras only): set, the floor is the lowest band of tops
    # dense enough, not the densest, and the slab goes up while its bands hold this fraction of the count a band
    # needs to be dense (floor_min_fraction of all tops; at least 2): tops inside it are no seats. None (default):
    # the densest band, raised tops from min_raise_m. Depth-supervised quick grid (nerf depth loss 0.02/0.02), 0.5:
    # seed-11 floor 40 -> 12 cm above the true one, monocular pelvis 54.3 -> 35.0 cm, MPJPE 976 -> 472 mm, PA-MPJPE
    # 135 -> 148 mm; default seed monocular pelvis 23.0 -> 26.8 cm: opt-in.
    floor_slab_fraction: float | None = Field(None, gt=0.0, le=1.0)
    # Neither the grid nor the SfM points give a floor: the feet of at least this many people placed from several
    # views (multi-shot fits) give it (support.from_people). None (default): off. Seed-11 demo (no floor found), on
    # at 2: monocular pelvis distance error 30.3 -> 25.1 cm and top-down 30.3 -> 25.7 cm, but cross-shot PCK@0.5
    # 86.7 -> 76.6 % and MPJPE 567 -> 625 mm (PA-MPJPE 110 -> 134): standing and walking fits got worse.
    people_floor_min: int | None = Field(None, ge=1)
    # The density grid's floor is photometric guesswork where SfM found no point on a plain floor (the generated demos'
    # quick NeRF: it sits on the scene box's bottom face, seed 11 with the depth loss 28 cm above the true floor):
    # further than this from the floor under the multi-shot fits' feet (support.from_people, at least
    # people_floor_min or 2 of them), the people's floor replaces it (scheduling.floor_checked_by_fits). None
    # (default): off. Depth loss on, 0.15: seed 11 monocular pelvis 47.5 -> 35.2 cm, MPJPE 739 -> 517 mm (loss off:
    # 24.7 cm, 468 mm); default seed unchanged (not fired); with nerf.scene_box.gravity_aligned (grid floor 27 cm
    # low) seed 11 29.3 -> 38.5 cm: the people's floor is no better than the grid's while the world scale is off.
    grid_floor_check_m: float | None = Field(None, gt=0.0)


Mode = Literal["calibrated", "partial", "uncalibrated"]


def _partial_fit(default: FitConfig, given: Any) -> Any:
    """A partial `fit` section overrides this fit's own defaults key by key (not FitConfig's generic ones)."""
    return deep_merge(default.model_dump(), given) if isinstance(given, Mapping) else given


def _multishot_fit() -> FitConfig:
    return FitConfig(stages=(FitStage(iters=6, free=("root",)), FitStage(iters=30)))


class OcclusionConfig(StrictModel):
    """Occlusion at a shot change (reid.occlusion_aware_cost): one 3D person is one detection per view, and
    a detection's joints hidden behind a nearer person are not evidence."""

    enabled: bool = True
    same_person_m: float = Field(0.3, gt=0.0)  # pelvis distance under which two fitted bodies are one person
    behind_m: float = Field(0.3, ge=0.0)  # a body this much farther from the camera than another is behind it
    box_margin: float = Field(0.05, ge=0.0)  # the occluder's box grown by this fraction of its size
    # A detection's own body (its cheapest pair) is trusted only when it fits (cost under own_max_cost) and
    # is unambiguous (the next pair costs own_margin more): panoptic_5view had both failures.
    own_max_cost: float = Field(0.08, gt=0.0)
    own_margin: float = Field(0.02, ge=0.0)


class MultiShotConfig(StrictModel):
    mode: Mode = "calibrated"
    fit: FitConfig = Field(default_factory=_multishot_fit)
    hypothesis_iters: int = Field(6, ge=1)  # root-only iterations to rank the monocular headings
    n_yaw: int = Field(4, ge=1)
    focal_factor: float = Field(1.0, gt=0.0)  # uncalibrated: focal = factor * max(width, height)
    glob_cost_weight: float = Field(1.0, ge=0.0)
    reproj_cap: float = Field(0.5, gt=0.0)  # per-joint error cap (fraction of person size) in the cost
    min_common_joints: int = Field(4, ge=1)  # pairs seeing fewer joints in both views cost inf
    # Per keypoint layout (PersonKeypoints.source; others: none), joints detected under this confidence are no
    # evidence in the pair fits (nor in their cost): BlazePose reports the joints it cannot see as guesses at a low
    # visibility (its confidence is the landmark's probability of being visible; generated episodes: a seated actor's
    # hidden ankles reported in 80 % of frames at 0.14-0.18), and guessed feet drawn towards the hips shrink the body.
    # Off by default: a trade. {"blazepose33": 0.5} (MediaPipe's own visibility threshold), humans reruns of the
    # default / seed-11 demos: heights from a shot change 21.0 -> 13.6 / 16.5 -> 16.0 cm (scale-free 4.6 -> 2.4 /
    # 5.7 -> 5.8 %), multi-shot pelvis 8.5 -> 6.0 / 9.2 -> 9.0 cm, but multi-shot MPJPE 126 -> 196 / 287 -> 300 mm
    # (a seated person's knees, seen at 0.26-0.30, go too) and monocular pelvis 24.9 -> 24.3 / 30.2 -> 32.2 cm. At 0.2
    # (the knees kept): heights 21.0 -> 16.2 / 16.5 -> 17.5 cm, multi-shot MPJPE 126 -> 166 / 287 -> 282 mm, monocular
    # pelvis 24.9 -> 21.0 / 30.2 -> 30.2 cm: the guessed feet, biased as they are, still hold the seated legs' pose.
    min_joint_confidence: dict[str, float] = Field(default_factory=dict)
    # Per keypoint layout (as min_joint_confidence), the ankles and feet alone (init.CONTACT_JOINTS) detected under
    # this confidence are no evidence in the pair fits: BlazePose's ankles and feet under 0.5 lie 0.06-0.12 box
    # diagonals off whether the truth sees them or not, while its knees under 0.5 are within 0.01-0.04 where seen (the
    # generated demos, bench/sitcom/heights.py). Off by default: a trade. At 0.5, multi-shot reruns of the default /
    # seed-11 demo (bench/sitcom/multishot.py --work, whose reruns read the demo's 2D as "body25"): MPJPE 154.3 -> 144.6 /
    # 302.6 -> 265.0 mm, PA-MPJPE 97.4 -> 98.8 / 145.4 -> 132.0 mm, heights from a shot change 13.7 -> 9.9 / 22.0 -> 22.0
    # cm, but top-down pelvis 7.5 -> 6.8 / 7.9 -> 10.7 cm and scale-free heights 3.8 -> 6.6 / 11.4 -> 4.5 %.
    min_foot_confidence: dict[str, float] = Field(default_factory=dict)
    # Per keypoint layout (as min_joint_confidence), calibrated mode: the pair fits' shape (and their start) comes from
    # the joints detected at this confidence or more; then, the shape frozen, a last root-and-pose stage (the fit's last
    # stage without "shape") fits all the detected joints, and the pair's cost is theirs: the guessed feet shrink the
    # body but hold a seated person's legs. Off by default: humans reruns, default / seed-11 demo, at {"blazepose33":
    # 0.5}: heights from a shot change 21.0 -> 13.6 / 16.5 -> 18.7 cm, multi-shot MPJPE 126 -> 169 / 287 -> 307 mm,
    # monocular pelvis 24.9 -> 30.2 / 30.2 -> 31.3 cm; at 0.2: heights 21.0 -> 11.8 / 16.5 -> 18.8 cm, multi-shot MPJPE
    # 126 -> 152 / 287 -> 282 mm, monocular pelvis 24.9 -> 22.2 / 30.2 -> 29.0 cm. The taller shape still has to meet
    # the feet guessed too near the hips, so the legs bend wrongly; and all joints in the cost change which start
    # (rest or seated) a pair keeps.
    shape_min_joint_confidence: dict[str, float] = Field(default_factory=dict)
    # calibrated: "glob" fits two bodies tied by E_glob (the paper); "shared" one body seen twice
    # (E_glob's limit: no motion between t and t+1).
    calibrated_bodies: Literal["glob", "shared"] = "glob"
    # Calibrated "glob": the two bodies of a pair may differ by one shared displacement (the poses tied as before),
    # with a Gaussian prior from the person's within-shot pelvis velocity in each image (px/s, each detection's track
    # at the change, at the pair's depth through the camera's focal) times the frames' time apart (their time_s):
    # each view with a track gives the move across its ray (deviation glob_displacement_default_m + half the move);
    # along the rays only a size prior (the default + the largest move seen); no track (one-frame shots): mean 0,
    # deviation glob_displacement_default_m. The pair's cost counts the disagreement less a displacement capped at
    # glob_displacement_cap_sigmas of the prior, so a wrong person does not become cheap. Off by default (a trade):
    # multi-shot reruns (bench/sitcom/multishot.py --work), default / seed-11 demo: MPJPE 154.3 -> 157.8 / 302.6 ->
    # 265.9 mm, top-down pelvis 7.5 -> 6.7 / 7.9 -> 7.0 cm, re-ID F1 0.900 / 0.750 unchanged, the walking actor's frame
    # before the change 188 -> 127 / 648 -> 305 mm, but heights from a shot change 13.7 -> 13.5 / 22.0 -> 38.1 cm.
    # The image velocity assumes a camera still within the shot (its own pan or dolly is counted as the person's).
    glob_displacement: bool = False
    glob_displacement_default_m: float = Field(0.01, gt=0.0, le=1.0)
    glob_displacement_cap_sigmas: float = Field(2.0, ge=0.0)
    # Calibrated: each detection's cheapest pair, where it costs more than flip_cost, is fitted again with
    # either detection's left/right labels mirrored, the cheaper kept. A swapped synthetic pair cost 0.035
    # (0.0005 mirrored back); true pairs cost <= 0.03 on pose2sim_lab, up to ~0.08 on Panoptic.
    flip: bool = True
    flip_cost: float = Field(0.01, ge=0.0)
    occlusion: OcclusionConfig = Field(default_factory=OcclusionConfig)
    # Calibrated: every pair is also fitted from a seated pose (thighs forward, knees bent), the cheaper fit
    # kept. From the rest pose a seated person's bent legs, foreshortened in a frontal view and seen with low
    # confidence, are fitted as a short standing body's straight legs (generated episode: 50-70 cm leg error).
    seated_hypothesis: bool = True
    seated_hip_rad: float = Field(1.5, ge=0.0, le=2.5)
    seated_knee_rad: float = Field(1.5, ge=0.0, le=2.5)
    # The pose prior of each hypothesis pulls towards its own initial pose (else towards the rest pose: legs
    # seen by nobody straighten).
    seated_prior: bool = True
    # With its own prior a hypothesis keeps the legs nobody sees as it started them: where the seen joints fit
    # both alike, the cost differs by noise. The seated fit must be this much cheaper (relative) to be kept.
    seated_margin: float = Field(0.1, ge=0.0, lt=1.0)
    # The seated fit's root and starting height from the triangulated joints aligned with the seated body (its start
    # pose), not the rest one's: a sitter's joints lie closer together, so the rest body's scale starts it short (a
    # 1.9 m sitter's true joints: 1.46 m against the rest body, 1.88 m against the seated one). Off by default: the fits
    # end near the same heights, and it is a trade: multi-shot reruns (bench/sitcom/multishot.py), default / seed-11
    # demo: MPJPE 147.5 -> 163.3 / 288.5 -> 260.0 mm, heights from a shot change 17.9 -> 21.9 / 24.6 -> 26.5 cm.
    seated_own_start: bool = False
    # Calibrated, with the set's support surfaces (the stage's: density grid or SfM floor, so only where monocular
    # use_support and use_camera give them, and before floor_checked_by_fits): where a pair's standing and
    # seated fits cost within this fraction of the cheaper (hidden legs: the cost is noise there), the one resting on
    # the set (its lowest joint on the floor, or a seated fit's hips on a seat: multishot.scene_residual) by
    # seated_scene_min_gap_m more than the other is kept. None: the cost alone. At 0.15, humans + analytics reruns of
    # the default / seed-11 demos: every figure unchanged (no near tie flipped at the defaults; seed 11 has no
    # support surfaces); with seated_own_start on, where the default demo's standing actor 2 flips to a seated fit
    # (160 -> 272 mm), it keeps it standing: multi-shot reruns (bench/sitcom/multishot.py) MPJPE 163.3 -> 150.9 mm.
    seated_scene_band: float | None = Field(0.15, ge=0.0)
    seated_scene_min_gap_m: float = Field(0.05, ge=0.0)
    # The seated fit's 2D hips moved away from the shoulders by this fraction of the 2D torso (multishot.seated_hips),
    # per keypoint layout (PersonKeypoints.source; others: none): a detector puts a flexed hip at the thigh's crease,
    # above the joint's centre. BlazePose against the generated episodes' true 2D (bench/sitcom/keypoint_bias.py):
    # seated hips +0.125 (default demo) and +0.135 (seed 11) torso lengths too high; standing ones +0.07..+0.13 and
    # -0.04..+0.02 (no steady offset), so the rest-pose fit keeps them as detected. Off by default: a constant read
    # off two generated episodes, and a trade there ({"blazepose33": 0.13}, default demo with the "people" masker:
    # heights from a shot change 20.8 -> 11.1 cm, multi-shot MPJPE 128 -> 120 mm, but monocular pelvis 18.0 -> 22.7 cm
    # and monocular MPJPE 401 -> 441 mm).
    seated_hip_shift: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _displacement_needs_two_bodies(self) -> "MultiShotConfig":
        if self.glob_displacement and self.calibrated_bodies == "shared":
            raise ValueError("glob_displacement moves one of two bodies: it needs calibrated_bodies 'glob', not 'shared'")
        return self

    @field_validator("seated_hip_shift", "min_joint_confidence", "min_foot_confidence", "shape_min_joint_confidence")
    @classmethod
    def _per_layout(cls, v: dict[str, float], info: ValidationInfo) -> dict[str, float]:
        unknown = sorted(set(v) - set(skeleton.SOURCE_TABLES))
        if unknown:
            raise ValueError(f"{info.field_name}: unknown keypoint layouts {unknown} (known: {sorted(skeleton.SOURCE_TABLES)})")
        top = 0.5 if info.field_name == "seated_hip_shift" else 1.0
        if any(not 0.0 <= x <= top for x in v.values()):
            raise ValueError(f"{info.field_name} values must lie in [0, {top}]")
        return v
    # Calibrated: E_structure (structure.py; the stage's density grid, where it has a trusted one) in a last stage of
    # structure_iters (FitConfig.refined_with_structure): a seated person's legs, barely seen, are kept out of the
    # sofa and the floor. Off with use_structure False (this fit's own switch; monocular.use_structure is the monocular
    # fits') or a weight of 0.
    use_structure: bool = True
    structure_weight: float = Field(5.0, ge=0.0)
    structure_iters: int = Field(10, ge=1)

    @field_validator("fit", mode="before")
    @classmethod
    def _over_default(cls, v: Any) -> Any:
        return _partial_fit(_multishot_fit(), v)


Ablation = Literal["full", "no_camera", "no_shape", "no_structure", "no_support", "no_context"]


def _monocular_fit() -> FitConfig:
    # One view constrains depth only through body size and foreshortening: a stronger pose prior and
    # a tighter robust scale than multi-shot fitting (tuned on pose2sim_lab: MPJPE 182 -> 123 mm).
    weights = FitWeights(pose_l2=0.5, reproj_gm_sigma=0.05, limits=20.0)
    return FitConfig(stages=(FitStage(iters=5, free=("root",)), FitStage(iters=20)), weights=weights)


class MonocularConfig(StrictModel):
    use_camera: bool = True
    use_shape: bool = True
    use_structure: bool = True
    fit: FitConfig = Field(default_factory=_monocular_fit)
    structure_weight: float = Field(5.0, ge=0.0)
    # E_structure refines a fit made without it: switched on from the start, it can trap the first
    # (root-only) iterations in a worse minimum (seen on pose2sim: feet grazing the blurred floor).
    structure_iters: int = Field(10, ge=1)
    focal_factor: float = Field(1.0, gt=0.0)
    # Shape free (no shot-change shape) with the calibrated camera: scale and depth are exactly
    # ambiguous in one view, so the height prior must carry the scale. At the fit's own height weight
    # (0.01) the sliders' proportion cues set it instead (H36M gt2d: heights 1.64, depth errors -0.19
    # and -0.62 m); at 1.0 a 1-std height costs what a 1 % reprojection error does (H36M gt2d MPJPE
    # S1 215 -> 96, S7 181 -> 82, S8 685 -> 550 mm; pose2sim no_shape cross-shot PCK 77.9 -> 92.1 %).
    # Not applied without the camera: there the focal is a guess (focal_factor), and a held height
    # turns its error straight into depth (pose2sim no_context PCK 43 -> 23 %). None: the fit's weight.
    free_shape_height_weight: float | None = Field(1.0, ge=0.0)
    n_yaw: int = Field(8, ge=1)  # headings tried; 8 rather than 4 fixed a back-to-front fit on H36M S1
    hypothesis_iters: int = Field(5, ge=1)
    # Headings (best root-only energies first) carried through the full fit; the lowest final energy
    # wins. The root-only ranking is made with the rest pose, which misranks bent poses (sitting).
    # Off by default: on H36M (gt2d, shape free) 8 full fits mended S5's sitting pose (PA-MPJPE 268 ->
    # 172 mm) but the lowest energy picked a worse S8 (37 -> 62 mm): one view's energy ranks poorly.
    full_fit_headings: int = Field(1, ge=1)
    # Ground contact (needs the camera and support surfaces): one view gives depth only through the
    # body's size; a person whose feet are seen standing or sitting on the set's floor is pinned by
    # where the feet meet it. The weight replaces fit.weights.support; the initial depth puts the
    # seen feet on the floor along their rays. It measures depth in metres: the stage fits in the metric world
    # (services/humans/world_scale.py) and leaves it off where the world's scale is only assumed; the surfaces
    # come from a trusted density grid or the SfM points (inputs.load_support).
    use_support: bool = True
    support_weight: float = Field(1.0, ge=0.0)
    support: SupportConfig = Field(default_factory=SupportConfig)  # how the surfaces are found
    # Shape free and the feet held by a support: the floor measures the body's scale, so the height prior
    # goes back to this weight (None: free_shape_height_weight). Held at 1.0 a tall person pinned by the
    # floor leans back to look shorter (H36M S7: 15 cm of pelvis depth; a synthetic 2 m person: 55 cm).
    support_height_weight: float | None = Field(0.01, ge=0.0)
    # A fit that sits, with no seen foot on the floor (none detected, or hidden by the set), and whose hips' ray
    # meets a seat: fitted again from the seat with its hips held there (the floor term's seat form), kept unless
    # its normalised reprojection error is over seat_max_reproj_ratio times the first fit's.
    seat: bool = True
    seat_max_reproj_ratio: float = Field(1.5, gt=0.0)
    # What can be a seat: a raised top this high above the floor (chairs, sofas, stools); a sofa's back or a
    # shelf behind a sitter whose seat the NeRF never saw (the sitter hid it) is not one.
    seat_heights_m: tuple[float, float] = (0.25, 0.8)
    # A seat the density grid misses (the quick NeRF's sofa: no top found) or that its sitter hid: each sitter placed
    # by a multi-shot fit marks one under its hips (support.with_seats), within this radius, for the monocular seat
    # refit of every sitter there. None: off.
    sitter_seat_radius_m: float | None = Field(0.3, gt=0.0)
    # Left/right: the mirrored labelling (skeleton.FLIP) is fitted too, in one more batch, and kept where
    # its normalised reprojection error is lower by flip_margin. "all" (default) tries it on every
    # person-frame: a swapped front view fits almost as well as it is (a body turned round: synthetic,
    # normalised error 0.002), so no cost threshold finds it, only the other labelling (0.0011). It
    # doubles the monocular fitting time. "ambiguous" tries it only where the facing is ambiguous (2D
    # shoulder width under flip_facing_ratio of the torso length: side views) or the fit costs over
    # flip_cost (normalised reprojection error); "off" never. Never without a seen face joint: then the
    # mirrored labelling is the same body turned round, as good a fit (H36M S1 with its 12 true 2D joints
    # picked it: 96 -> 346 mm).
    flip: Literal["off", "ambiguous", "all"] = "all"
    # Whether a mirrored labelling that wins is kept (with flip_turned_check: only where it still wins there). False
    # (default): the mirrored fit is only a start, turned round, for the labels as they are (flip_turned_check), kept
    # where that fits better than the first fit. One view barely tells a body from its depth-mirror (the other
    # labelling turned round), and on detected 2D the mirror wins on the wrong bodies: generated demos (default / seed
    # 11), 17 and 6 kept mirrors, none on a detection whose 2D was swapped, every one turned 90-180 deg off. False,
    # humans + analytics rerun on linked copies (bench.sitcom.rescore, bench.sitcom.monocular): cross-shot PCK@0.5 81.7
    # -> 85.3 / 85.1 -> 91.2 %, monocular MPJPE 298 -> 285 / 487 -> 455 mm, fits turned over 45 deg 23 -> 7 / 10 -> 4,
    # at a cost: pelvis distance error 14.9 -> 15.2 / 25.4 -> 26.7 cm, monocular top-down pelvis 13.9 -> 15.4 / 25.9 ->
    # 27.0 cm, default gaze looks-at 66.0 -> 61.9 %. H36M monocular bench unchanged either way (flip "off" instead: S5
    # detected 343 -> 513 mm; seed 11 91.1 %, 27.8 cm).
    flip_keep_mirror: bool = False
    flip_margin: float = Field(0.25, ge=0.0, lt=1.0)  # the mirrored fit's normalised error must be this much lower
    flip_facing_ratio: float = Field(0.35, ge=0.0)
    flip_cost: float = Field(0.06, ge=0.0)
    # Where the mirrored labelling wins, the labelling as it is is fitted again from the mirrored fit turned round
    # and the mirror kept only if it still wins by flip_margin: a first fit that missed its facing makes the mirror
    # win without any swap (generated episode: every mirrored monocular fit, 8 of 8, faced over 45 deg off).
    flip_turned_check: bool = True

    @field_validator("fit", mode="before")
    @classmethod
    def _over_default(cls, v: Any) -> Any:
        return _partial_fit(_monocular_fit(), v)

    @staticmethod
    def ablation(name: Ablation, **overrides) -> MonocularConfig:
        flags = {
            "full": {},
            "no_camera": {"use_camera": False},
            "no_shape": {"use_shape": False},
            "no_structure": {"use_structure": False},
            "no_support": {"use_support": False},
            "no_context": {"use_camera": False, "use_shape": False, "use_structure": False, "use_support": False},
        }[name]
        return MonocularConfig(**{**flags, **overrides})
