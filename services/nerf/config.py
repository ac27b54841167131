"""Settings of the NeRF stage (episode option key "nerf") and of its parts: importable without torch, so the
API validates options without loading the trainer."""

from __future__ import annotations

from typing import Annotated, Any, Literal, Union

from pydantic import Field, model_validator

from shared.contracts.scene import SceneBoxConfig
from shared.geometry.grid_quality import GridQualityConfig
from shared.stage_contract import StrictModel

Background = Literal["black", "white", "gray", "random"]


class HashGridConfig(StrictModel):
    num_levels: int = Field(16, ge=1)
    features_per_level: int = Field(2, ge=1)
    log2_table_size: int = Field(19, ge=4, le=26)
    base_resolution: int = Field(16, ge=1)
    max_resolution: int = Field(2048, ge=1)
    init_scale: float = 1e-4


# CPU-sized default (Instant-NGP uses 16 levels, 2^19 rows, 2048): 4 dense + 8 hashed levels.
CPU_HASH_GRID = HashGridConfig(num_levels=12, log2_table_size=17, base_resolution=16, max_resolution=1024)


class FieldConfig(StrictModel):
    hash_grid: HashGridConfig = CPU_HASH_GRID
    density_hidden: int = Field(64, ge=1)
    density_layers: int = Field(1, ge=0)
    geo_feat_dim: int = Field(15, ge=1)
    color_hidden: int = Field(64, ge=1)
    color_layers: int = Field(2, ge=1)
    sh_degree: int = Field(4, ge=1, le=4)
    appearance_dim: int = Field(16, ge=0)  # 0: no per-image appearance
    use_transient: bool = True
    transient_dim: int = Field(16, ge=1)
    transient_hidden: int = Field(32, ge=1)
    transient_layers: int = Field(1, ge=0)
    beta_min: float = Field(0.1, gt=0.0)
    density_bias: float = 0.0  # pre-activation shift of σ = exp(·); initial σ ~ 1 per model unit


class OccupancyConfig(StrictModel):
    resolution: int = Field(64, ge=4)
    # 32 and a 10 % subset (plus the occupied cells): fox, 1 thread, the update cost 15.6 -> 6.5 ms of a 106 ms step.
    update_every: int = Field(32, ge=1)
    start_step: int = Field(16, ge=0)  # no update before: the untrained field says nothing about space
    warmup_steps: int = Field(256, ge=0)  # every cell is re-evaluated during warm-up; a subset after
    subset_fraction: float = Field(0.1, gt=0.0, le=1.0)
    ema_decay: float = Field(0.95, gt=0.0, lt=1.0)
    opacity_threshold: float = Field(0.01, gt=0.0)  # a cell is empty if one step through it is this transparent
    eval_chunk: int = Field(65536, ge=1024)


class HashModelConfig(StrictModel):
    kind: Literal["nerfw-hash"] = "nerfw-hash"
    field: FieldConfig = FieldConfig()
    occupancy: OccupancyConfig = OccupancyConfig()
    # Marching step = box diagonal (2√3) / this. Fox, 300 s on one CPU thread: 256 gave +0.5 dB held-out
    # over 128 (coarse steps blur surfaces); 512 lost it again to slower steps.
    steps_per_diagonal: int = Field(256, ge=16)
    early_stop_eps: float = Field(1e-4, ge=0.0)  # samples behind this transmittance are dropped
    prune_alpha: float = Field(1e-3, ge=0.0)  # samples whose static opacity is below this are dropped
    # Find those two with a gradient-free density pass. "auto" runs it only while it pays: it is
    # skipped (and re-tried every `prepass_retry` steps) once it keeps over `prepass_max_keep`.
    density_prepass: Literal["auto", "on", "off"] = "auto"
    prepass_max_keep: float = Field(0.6, gt=0.0, le=1.0)
    prepass_retry: int = Field(16, ge=1)
    transient_start_step: int = Field(500, ge=0)  # static-only (plain MSE) before: β would swallow everything
    # Static renders outside training march this many steps at a time and drop every ray that became opaque
    # (early termination); 0 marches the whole ray at once, as training does.
    render_segment_steps: int = Field(32, ge=0)
    near_min: float = Field(0.02, ge=0.0)  # model units in front of the camera centre
    embedding_lr_factor: float = Field(0.1, gt=0.0)
    train_background: Background = "random"
    eval_background: Background = "black"


class BaselineModelConfig(StrictModel):
    kind: Literal["nerfw-baseline"] = "nerfw-baseline"
    depth: int = Field(8, ge=2)
    width: int = Field(256, ge=8)
    skip_layer: int = 4
    pos_frequencies: int = Field(10, ge=0)
    dir_frequencies: int = Field(4, ge=0)
    num_coarse: int = Field(64, ge=2)
    num_fine: int = Field(64, ge=0)
    appearance_dim: int = Field(48, ge=0)
    use_transient: bool = True
    transient_dim: int = Field(16, ge=1)
    transient_layers: int = Field(4, ge=1)
    beta_min: float = Field(0.1, gt=0.0)
    transient_start_step: int = Field(500, ge=0)  # as the hash model: static-only (plain MSE) before
    near_min: float = Field(0.02, ge=0.0)
    train_background: Background = "random"
    eval_background: Background = "black"


ModelConfig = Annotated[Union[HashModelConfig, BaselineModelConfig], Field(discriminator="kind")]


class LossConfig(StrictModel):
    lambda_u: float = Field(0.01, ge=0.0)  # weight of the mean transient density
    beta_log_offset: float = 3.0  # NeRF-W (nerf_pl) adds 3 so the log β term stays positive: no effect on grads
    coarse_weight: float = Field(1.0, ge=0.0)  # the baseline's coarse render, plain MSE
    distortion_weight: float = Field(0.0, ge=0.0)  # mip-NeRF 360 distortion: turns early fog into surfaces
    # Sparse depth rays (DS-NeRF style; TrainerConfig.sparse_depth): a camera that saw an SfM point sees it through
    # free space. free_space: the static weight in front of the point's depth band; surface: the light that passes
    # the band (the ray should end there). Both 0: no depth rays. Free space alone emptied the demo's set (0.1, no
    # surface term: PSNR 10.5 dB from step 250): the surface term keeps density where the points are.
    depth_free_space_weight: float = Field(0.0, ge=0.0)
    depth_surface_weight: float = Field(0.0, ge=0.0)

    @property
    def uses_sparse_depth(self) -> bool:
        return self.depth_free_space_weight > 0 or self.depth_surface_weight > 0


class SparseDepthConfig(StrictModel):
    """Which SfM observations become depth rays (from a training camera's centre straight through the point)."""

    rays_per_step: int = Field(128, ge=1)
    band: float = Field(0.05, gt=0.0, lt=1.0)  # half-width of the point's depth band, a share of its depth
    min_band_steps: float = Field(2.0, ge=0.5)  # and at least this many marching steps
    min_track_length: int = Field(3, ge=2)  # points seen by fewer images are too loosely triangulated
    max_error_px: float = Field(2.0, gt=0.0)  # points of larger mean reprojection error are dropped


class TrainerConfig(StrictModel):
    model: ModelConfig = Field(default_factory=HashModelConfig)  # a factory: no object default in the JSON schema, which client generators refuse
    loss: LossConfig = LossConfig()
    sparse_depth: SparseDepthConfig = SparseDepthConfig()  # used when loss.uses_sparse_depth
    # The budget is work, not time: `max_steps` (or an earlier plateau) is the target and the learning-rate schedule
    # runs over it, so a busy machine takes longer for the same set; `time_budget_s` only caps the training time
    # and, when it cuts training short, the stage warns with the steps reached and the PSNR measured.
    max_steps: int = Field(30000, ge=1)
    # CPU-tuned: many small steps beat few big ones (fox, 1 thread: 256 rays/step, lr 2e-2 was best).
    batch_rays: int = Field(256, ge=1)
    lr: float = Field(2e-2, gt=0.0)
    lr_final_ratio: float = Field(0.1, gt=0.0, le=1.0)  # exponential decay over the run (steps or budget)
    warmup_steps: int = Field(20, ge=0)
    time_budget_s: float | None = Field(None, gt=0.0)  # cap on training time; evaluation is not counted
    # Stop early once the curve metric gained less than `plateau_db` over the last `plateau_points` curve points.
    plateau_db: float | None = Field(None, gt=0.0)
    plateau_points: int = Field(4, ge=2)
    # Torch intra-op threads while training: "auto" takes the cores other processes leave free (measured before
    # training and every `threads_check_s`), at most `max_threads`; two threads on one free core collapse.
    threads: int | Literal["auto"] = "auto"
    # 1: at 256 rays a step the kernels are too small for a second thread (fox, quiet 2-core machine: 2 threads made
    # 456 steps a minute, about what 1 thread makes); raise it where bench/nerf/load.py shows 2_over_1_quiet >= 1.6.
    # With 1, "auto" measures nothing and trains on one thread.
    max_threads: int = Field(1, ge=1)
    threads_check_s: float = Field(10.0, gt=0.0)
    checkpoint_interval: int = Field(500, ge=1)  # steps
    eval_interval: int = Field(250, ge=1)  # steps between curve points
    eval_every_s: float | None = Field(None, gt=0.0)  # or: training seconds between curve points
    eval_at_s: list[float] = []  # and: curve points when training time passes these (early, dense points)
    eval_rays: int = Field(4096, ge=1)  # fixed training rays for the default curve metric
    log_interval: int = Field(10, ge=1)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    flush_denormal: bool = True  # CPU: denormal floats (tiny grads) made steps ~3x slower; process-wide flag

    @model_validator(mode="before")
    @classmethod
    def _default_model_kind(cls, data: Any) -> Any:
        model = data.get("model") if isinstance(data, dict) else None
        if isinstance(model, dict) and "kind" not in model:
            data = {**data, "model": {**model, "kind": "nerfw-hash"}}
        return data

    @property
    def uses_sparse_depth(self) -> bool:
        """The loss weights the depth rays and the model can march them (the baseline trains without: its default)."""
        return self.loss.uses_sparse_depth and isinstance(self.model, HashModelConfig)

    @model_validator(mode="after")
    def _depth_needs_hash_model(self) -> "TrainerConfig":
        # Refused only where the user set a weight: a default that turns the loss on leaves the baseline training without.
        asked = self.loss.model_fields_set & {"depth_free_space_weight", "depth_surface_weight"}
        if asked and self.loss.uses_sparse_depth and not isinstance(self.model, HashModelConfig):
            raise ValueError("the sparse depth loss (trainer.loss.depth_free_space_weight, depth_surface_weight) needs "
                             "the nerfw-hash model")
        return self


class DataConfig(StrictModel):
    downscale: float = Field(1.0, ge=1.0)
    use_masks: bool = True
    mask_dilate_px: int = Field(0, ge=0)  # at the downscaled resolution


class ViewSelectionConfig(StrictModel):
    num_views: int | None = Field(None, ge=1)  # None: min(number of registered frames, max_views)
    max_views: int = Field(100, ge=1)
    direction_weight: float = Field(1.0, ge=0.0)  # λ: a unit of direction vs a unit of normalised position
    kmeans_iters: int = Field(50, ge=1)
    seed: int = 0


class AppearanceConfig(StrictModel):
    steps: int = Field(40, ge=0)
    # Rays shaded per step, drawn from `fit_rays` pixels of the fitted half marched once. Fox (own SfM, 1/4 res.,
    # 2 held-out images): 512 of 4,096 scored 0.04 dB below 2,048 rays re-marched every step, 4.2x faster.
    batch_rays: int = Field(512, ge=1)
    fit_rays: int = Field(4096, ge=1)
    lr: float = Field(5e-2, gt=0.0)
    init: str = Field("mean", pattern="^(mean|zero)$")  # start from the mean training embedding, or zeros
    chunk_rays: int = Field(8192, ge=1)
    score_initial: bool = False  # also score the right half before optimisation (one more render)
    seed: int = 0


class NerfStageConfig(StrictModel):
    views: ViewSelectionConfig = ViewSelectionConfig()
    data: DataConfig = DataConfig(downscale=4.0)
    scene_box: SceneBoxConfig = SceneBoxConfig()
    trainer: TrainerConfig = TrainerConfig(max_steps=5000, time_budget_s=3600.0)
    grid_resolution: int = Field(128, ge=2)
    grid_quality: GridQualityConfig = GridQualityConfig()  # when the human fitter may trust the grid
    # Renders after training should cost at most a tenth of it. A rendered pixel costs about a fifth of a trained
    # ray, but the orbit has more pixels than 5,000 steps x 256 rays train. Fox (own SfM, portrait, quiet, 5,000
    # steps in 444 s): 24 frames 128 px wide took 46-56 s (10.5-12.6 %), 20 frames 112 px wide 29 s (6.6 %);
    # `python -m bench.nerf.orbit_share RUN --sizes 24x128,20x112`.
    heldout_renders: int = Field(2, ge=0)  # registered frames not trained on, rendered for a look
    mesh: bool = True
    video: bool = True  # orbit video of the set (nerf/orbit.mp4)
    video_frames: int = Field(20, ge=2)
    video_width: int = Field(112, ge=16)  # pixels; height from the median camera's aspect
    checkpoint_sync_s: float = Field(60.0, ge=0.0)  # upload a new local checkpoint at most this often
