"""Artifact keys, relative to an episode's prefix in the store (or to OUT_DIR on the command line)."""

INPUT_PREFIX = "input/"  # uploaded episode files
KNOWN_CAMERAS = "known_cameras.json"  # user-supplied cameras: SfM is skipped
FRAMES_INDEX = "frames.json"  # sitcoms3d.frames/v1
FRAMES_PREFIX = "frames/"  # the frames every stage works on, keyed by image_name
MASKS_PREFIX = "masks/"  # person masks, uint8 PNG, 255 = person
CAMERAS = "cameras.json"  # sitcoms3d.cameras/v1
SFM_REPORT = "sfm/report.json"
SFM_MODEL_BINARY = "sfm/model/binary/"
SFM_MODEL_TEXT = "sfm/model/text/"
SPARSE_POINTS = "sfm/points3d.ply"
EXPORT_SITCOMS3D = "exports/sitcoms3d/cameras.json"
EXPORT_SITCOMS3D_COLMAP = "exports/sitcoms3d/colmap/"  # the release's layout: camera id = image id, names unprefixed
# The release's images and person segmentations (1 = person) at full resolution (its loader; nerfstudio's Sitcoms3D
# parser at downscale 1) and / 4 (that parser's default), their class list
EXPORT_SITCOMS3D_FULL_IMAGES = "exports/sitcoms3d/images/"
EXPORT_SITCOMS3D_FULL_SEGMENTATIONS = "exports/sitcoms3d/segmentations/"
EXPORT_SITCOMS3D_IMAGES = "exports/sitcoms3d/images_4/"
EXPORT_SITCOMS3D_SEGMENTATIONS = "exports/sitcoms3d/segmentations_4/"
EXPORT_SITCOMS3D_CLASSES = "exports/sitcoms3d/panoptic_classes.json"
EXPORT_NERFSTUDIO = "exports/nerfstudio/transforms.json"  # paths relative to its folder; no top-level intrinsics
EXPORT_NERFSTUDIO_MASKS = "exports/nerfstudio/masks/"  # <image_name>.png, nerfstudio's polarity: 0 = ignore (people)
EXPORT_NERFSTUDIO_POINTS = "exports/nerfstudio/sparse_pc.ply"  # sparse points in the transforms' world
EXPORT_INSTANT_NGP = "exports/instant_ngp/transforms.json"  # top-level camera (instant-ngp) + per-frame intrinsics
HUMANS_KEYPOINTS = "humans/keypoints.json"  # sitcoms3d.keypoints/v1: 2D detections per registered frame
HUMANS = "humans/humans.json"  # sitcoms3d.humans/v1 (shared.contracts.humans.HumansFile)
HUMANS_REID = "humans/reid.json"  # sitcoms3d.reid/v1: matches per shot change
HUMANS_PEOPLE = "humans/people.json"  # sitcoms3d.people/v1: tracks and heights
HUMANS_REPORT = "humans/report.json"
HUMANS_MESHES_PREFIX = "humans/meshes/"  # <image_name>/person_<track>_det<detection>.glb: +Y up, metres where the world
# scale is known (else SfM units); _colmap.glb: the SfM world; or .obj: the SfM world (humans/exports.py)
HUMANS_SCENE_GLB = "humans/scene.glb"  # the set, the cameras and one frame's people: +Y up, metres where known
EXPORT_HUMAN_DATA = "exports/sitcoms3d/human_data.json"
EXPORT_HUMAN_PAIRS = "exports/sitcoms3d/human_pairs.json"
NERF_VIEWS = "nerf/selected_views.json"  # the frames NeRF-W trained on
NERF_SCENE_BOX = "nerf/scene_box.json"  # world <-> model mapping of the NeRF
NERF_CHECKPOINT = "nerf/checkpoint.pt"  # resumed by a re-delivered or restarted task
NERF_DENSITY_GRID = "nerf/density_grid.npz"  # shared.geometry.density_grid.DensityGrid: read by the human fitter
NERF_TRAINING = "nerf/training.json"  # PSNR against training time, steps, how training stopped
NERF_RENDERS_PREFIX = "nerf/renders/"  # held-out views: <stem>_rgb.png, <stem>_depth.png (mm), <stem>_depth.npy
NERF_MESH = "nerf/mesh.ply"  # marching cubes on the density grid (world units)
NERF_MESH_GLB = "nerf/mesh.glb"  # the same mesh as glTF binary for viewers: +Y up (cameras' mean up), SfM units
NERF_MESH_GLB_COLMAP = "nerf/mesh_colmap.glb"  # the same mesh as glTF binary in the SfM (COLMAP) world
NERF_VIDEO = "nerf/orbit.mp4"  # orbit of the set around the point the cameras look at, mean appearance
ANALYTICS_GAZE = "analytics/gaze.json"  # sitcoms3d.gaze/v1 (shared.contracts.analytics.GazeFile)
ANALYTICS_PLOTS_PREFIX = "analytics/plots/"  # PNG: fov_histogram, cameras_topdown, people_heatmap, screen_time, shot_lengths
ANALYTICS = "analytics/analytics.json"  # sitcoms3d.analytics/v1 (AnalyticsFile), written last
