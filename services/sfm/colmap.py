"""The COLMAP part of the stage (pycolmap). Runs inside its own process (see process.py): pycolmap and OpenCV
bundle clashing image libraries, and a process can be killed at once when the job is cancelled.

1. SIFT on keyframes (one camera per frame, SfmConfig.camera_model: TV cameras zoom), person pixels masked out.
2. Matching chosen by keyframe count: exhaustive, or retrieval + sequential neighbours for large episodes.
3. Incremental mapping on keyframes; the largest model is kept.
4. Remaining frames (inside shots) matched to keyframes and registered with the keyframe poses fixed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from pydantic import BaseModel

from services.sfm.config import SfmConfig
from services.sfm.retrieval import sequential_pairs, similarity_matrix, top_k_pairs
from shared.concurrency import usable_cores

Report = Callable[[float, str], None]
# Fewest images per extraction run (_extract): below it, a run's database and merge cost more than its thread gains.
_MIN_RUN_IMAGES = 8


class ColmapJob(BaseModel):
    image_dir: Path
    mask_dir: Path | None = None  # COLMAP masks: <image_name>.png, 0 where features are dropped
    keyframes: list[str]
    samples: list[str] = []
    work_dir: Path
    config: SfmConfig = SfmConfig()


class ImageResult(BaseModel):
    name: str
    registered: bool
    intrinsics: list[list[float]] | None = None
    cam_from_world: list[list[float]] | None = None  # 3x4, OpenCV axes
    radial_k1: float | None = None  # SIMPLE_RADIAL's k (OpenCV's k1); None for SIMPLE_PINHOLE
    reprojection_error_px: float | None = None
    num_points: int = 0


class ColmapResult(BaseModel):
    model_dir: Path
    text_dir: Path
    points_ply: Path
    images: list[ImageResult]
    num_points3d: int
    mean_reprojection_error_px: float
    matching_strategy: str
    timings_s: dict[str, float]


def _pycolmap():
    import cv2  # noqa: F401  (cv2 before pycolmap: the reverse order aborts on PNG reads)
    import pycolmap

    return pycolmap


def _reader_options(pycolmap, job: ColmapJob):
    opts = pycolmap.ImageReaderOptions()
    opts.camera_model = job.config.camera_model
    if job.mask_dir is not None and job.config.use_masks:
        opts.mask_path = str(job.mask_dir)
    return opts


def _extraction_options(pycolmap, cfg: SfmConfig):
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = cfg.max_image_size
    opts.num_threads = _ordered_threads(cfg)
    opts.sift.max_num_features = cfg.max_num_features
    return opts


def _ordered_threads(cfg: SfmConfig) -> int:
    """Threads for COLMAP's own extraction and mapping: SIFT extraction numbers the images as its threads finish
    them, and Ceres's sums follow thread scheduling, when they run on several (`_extract` runs threads of its own)."""
    return 1 if cfg.deterministic else cfg.num_threads


def _matching_options(pycolmap, cfg: SfmConfig):
    opts = pycolmap.FeatureMatchingOptions()
    # Every pair is matched and verified on its own, its RANSAC seeded (_verification_options), and stored by pair
    # id: the same matches on any number of threads (demo episode: 408 pairs, 1 and 2 threads, the same tables).
    opts.num_threads = cfg.num_threads
    opts.max_num_matches = cfg.matching.max_num_matches
    opts.sift.max_ratio = cfg.matching.max_ratio
    return opts


def _extract_into(pycolmap, db_path: Path, job: ColmapJob, names: list[str], threads: int) -> None:
    opts = _extraction_options(pycolmap, job.config)
    opts.num_threads = threads
    pycolmap.extract_features(
        db_path, job.image_dir, image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE,
        reader_options=_reader_options(pycolmap, job), extraction_options=opts, device=pycolmap.Device.cpu,
    )


def _extract(pycolmap, db_path: Path, job: ColmapJob, names: list[str]) -> None:
    """SIFT on `names`, added to the database. Deterministic on several threads: each thread extracts a run of the
    names (at least _MIN_RUN_IMAGES) into a database of its own on one thread, the runs are merged in order among
    themselves, then once into `db_path` (Database.merge numbers the cameras and images as its inputs list them, so
    the images already there keep their ids). Demo episode, 16 keyframes in 2 runs: the cameras, images, rigs,
    frames, keypoints and descriptors tables of one extraction on one thread."""
    cores = usable_cores() if job.config.num_threads <= 0 else job.config.num_threads
    threads = min(cores, len(names) // _MIN_RUN_IMAGES)
    if not job.config.deterministic or threads <= 1:
        _extract_into(pycolmap, db_path, job, names, _ordered_threads(job.config))
        return
    bounds = np.linspace(0, len(names), threads + 1).round().astype(int)
    runs = [db_path.with_name(f"{db_path.stem}.run{k}.db") for k in range(threads)]
    temporary = list(runs)
    try:
        for run in runs:
            run.unlink(missing_ok=True)
        with ThreadPoolExecutor(threads) as pool:  # pycolmap releases the GIL while it extracts
            list(pool.map(lambda k: _extract_into(pycolmap, runs[k], job, names[bounds[k]:bounds[k + 1]], 1),
                          range(threads)))
        merged = runs[0]
        for k, run in enumerate(runs[1:]):
            merged = _merged(pycolmap, merged, run, db_path.with_name(f"{db_path.stem}.merged{k}.db"), temporary)
        if db_path.exists():  # the database's own tables (keyframes, their matches) are copied once
            merged = _merged(pycolmap, db_path, merged, db_path.with_name(f"{db_path.stem}.merged.db"), temporary)
        merged.replace(db_path)
    finally:
        for path in temporary:
            path.unlink(missing_ok=True)


def _merged(pycolmap, first: Path, second: Path, out: Path, temporary: list[Path]) -> Path:
    """`out`: the database of `first` then `second` (Database.merge), listed in `temporary`."""
    temporary.append(out)
    out.unlink(missing_ok=True)
    handles = [pycolmap.Database.open(str(path)) for path in (first, second, out)]
    try:
        pycolmap.Database.merge(*handles)
    finally:
        for handle in handles:
            handle.close()
    return out


def _descriptors_by_name(pycolmap, db_path: Path) -> dict[str, np.ndarray]:
    db = pycolmap.Database.open(str(db_path))
    try:
        return {im.name: np.asarray(db.read_descriptors(im.image_id).data) for im in db.read_all_images()}
    finally:
        db.close()


def _verification_options(pycolmap, cfg: SfmConfig):
    """Two-view geometry (RANSAC per image pair), seeded: COLMAP draws a fresh seed per run otherwise."""
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = cfg.random_seed
    return opts


def _match_pairs(pycolmap, db_path: Path, pairs: list[tuple[str, str]], job: ColmapJob) -> None:
    if not pairs:
        return
    pairs_file = job.work_dir / f"pairs_{len(pairs)}_{time.monotonic_ns()}.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(db_path, matching_options=_matching_options(pycolmap, job.config),
                               pairing_options=pairing, verification_options=_verification_options(pycolmap, job.config),
                               device=pycolmap.Device.cpu)


def choose_strategy(cfg: SfmConfig, n_keyframes: int) -> str:
    if cfg.matching.strategy != "auto":
        return cfg.matching.strategy
    return "exhaustive" if n_keyframes <= cfg.matching.exhaustive_max_images else "retrieval"


def _match_keyframes(pycolmap, db_path: Path, job: ColmapJob, strategy: str) -> None:
    if strategy == "exhaustive":
        pycolmap.match_exhaustive(db_path, matching_options=_matching_options(pycolmap, job.config),
                                  verification_options=_verification_options(pycolmap, job.config),
                                  device=pycolmap.Device.cpu)
        return
    names = job.keyframes  # in episode (time) order
    desc = _descriptors_by_name(pycolmap, db_path)
    sim = similarity_matrix([desc[n] for n in names], seed=job.config.random_seed)
    idx = top_k_pairs(sim, job.config.matching.retrieval_neighbours)
    idx |= sequential_pairs(len(names), job.config.matching.sequential_overlap)
    _match_pairs(pycolmap, db_path, [(names[i], names[j]) for i, j in sorted(idx)], job)


def _registration_pairs(pycolmap, db_path: Path, job: ColmapJob, registered_keyframes: list[str]
                        ) -> list[tuple[str, str]]:
    k = job.config.matching.registration_neighbours
    if len(registered_keyframes) <= k:
        return [(s, kf) for s in job.samples for kf in registered_keyframes]
    desc = _descriptors_by_name(pycolmap, db_path)
    names = registered_keyframes + job.samples
    sim = similarity_matrix([desc[n] for n in names], seed=job.config.random_seed)
    n_kf = len(registered_keyframes)
    pairs = []
    for si, sample in enumerate(job.samples):
        row = sim[n_kf + si, :n_kf]
        pairs += [(sample, registered_keyframes[j]) for j in np.argsort(-row)[:k]]
    return pairs


def _mapper_options(pycolmap, cfg: SfmConfig, fix_existing: bool = False):
    opts = pycolmap.IncrementalPipelineOptions()
    opts.min_model_size = cfg.min_model_size
    opts.num_threads = _ordered_threads(cfg)
    opts.random_seed = cfg.random_seed
    opts.mapper.random_seed = cfg.random_seed
    opts.triangulation.random_seed = cfg.random_seed
    opts.ba_refine_focal_length = True
    opts.ba_refine_principal_point = False
    opts.fix_existing_frames = fix_existing
    return opts


def _largest(recs: dict):
    if not recs:
        return None
    return max(recs.values(), key=lambda r: r.num_reg_images())


def radial_k1(cam) -> float | None:
    """SIMPLE_RADIAL's parameters are f, cx, cy, k: its k is OpenCV's k1 on normalised coordinates."""
    return float(cam.params[3]) if cam.model.name == "SIMPLE_RADIAL" else None


def image_results(rec, names: list[str]) -> list[ImageResult]:
    by_name = {im.name: im for im in rec.images.values()} if rec is not None else {}
    out = []
    for name in names:
        im = by_name.get(name)
        if im is None or not im.has_pose:
            out.append(ImageResult(name=name, registered=False))
            continue
        cam = rec.cameras[im.camera_id]
        cfw = im.cam_from_world()
        errors = []
        for p2 in im.points2D:
            if p2.has_point3D():
                xyz = rec.points3D[p2.point3D_id].xyz
                proj = cam.img_from_cam(cfw * xyz)
                errors.append(float(np.linalg.norm(np.asarray(proj) - np.asarray(p2.xy))))
        out.append(ImageResult(
            name=name, registered=True, intrinsics=np.asarray(cam.calibration_matrix()).tolist(),
            cam_from_world=np.asarray(cfw.matrix()).tolist(), radial_k1=radial_k1(cam),
            reprojection_error_px=float(np.mean(errors)) if errors else None, num_points=len(errors),
        ))
    return out


def reconstruct(job: ColmapJob, report: Report) -> ColmapResult:
    pycolmap = _pycolmap()
    pycolmap.set_random_seed(job.config.random_seed)  # what the options above do not reach
    job.work_dir.mkdir(parents=True, exist_ok=True)
    db_path = job.work_dir / "database.db"
    db_path.unlink(missing_ok=True)
    timings: dict[str, float] = {}
    strategy = choose_strategy(job.config, len(job.keyframes))

    t = time.perf_counter()
    report(0.05, f"extracting SIFT on {len(job.keyframes)} keyframes")
    _extract(pycolmap, db_path, job, job.keyframes)
    timings["extract_keyframes"] = time.perf_counter() - t

    t = time.perf_counter()
    report(0.30, f"matching keyframes ({strategy})")
    _match_keyframes(pycolmap, db_path, job, strategy)
    timings["match_keyframes"] = time.perf_counter() - t

    t = time.perf_counter()
    report(0.50, "incremental mapping")
    sparse = job.work_dir / "sparse_keyframes"
    sparse.mkdir(exist_ok=True)
    rec = _largest(pycolmap.incremental_mapping(db_path, job.image_dir, sparse, _mapper_options(pycolmap, job.config)))
    timings["map_keyframes"] = time.perf_counter() - t
    if rec is None:
        raise RuntimeError("incremental mapping found no model: too few matches between keyframes")

    if job.samples:
        t = time.perf_counter()
        report(0.75, f"registering {len(job.samples)} frames inside shots")
        registered = [n for n in job.keyframes if (im := rec.find_image_with_name(n)) is not None and im.has_pose]
        _extract(pycolmap, db_path, job, job.samples)
        _match_pairs(pycolmap, db_path, _registration_pairs(pycolmap, db_path, job, registered), job)
        base = job.work_dir / "model_keyframes"
        base.mkdir(exist_ok=True)
        rec.write(base)
        extended = job.work_dir / "sparse_all"
        extended.mkdir(exist_ok=True)
        recs = pycolmap.incremental_mapping(db_path, job.image_dir, extended,
                                            _mapper_options(pycolmap, job.config, fix_existing=True),
                                            input_path=base)
        rec = _largest(recs) or rec
        timings["register_samples"] = time.perf_counter() - t

    report(0.95, "writing the model")
    model_dir = job.work_dir / "model" / "binary"
    text_dir = job.work_dir / "model" / "text"
    model_dir.mkdir(parents=True, exist_ok=True)
    text_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(model_dir))
    rec.write_text(str(text_dir))
    ply = job.work_dir / "points3d.ply"
    rec.export_PLY(str(ply))
    return ColmapResult(
        model_dir=model_dir, text_dir=text_dir, points_ply=ply,
        images=image_results(rec, job.keyframes + job.samples), num_points3d=rec.num_points3D(),
        mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
        matching_strategy=strategy, timings_s=timings,
    )


def load_points(model_dir: Path) -> np.ndarray:
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(model_dir))
    return np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
