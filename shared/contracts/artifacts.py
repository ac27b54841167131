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
EXPORT_NERFSTUDIO = "exports/nerfstudio/transforms.json"
HUMANS_KEYPOINTS = "humans/keypoints.json"  # sitcoms3d.keypoints/v1: 2D detections per registered frame
HUMANS = "humans/humans.json"  # sitcoms3d.humans/v1 (shared.contracts.humans.HumansFile)
HUMANS_REID = "humans/reid.json"  # sitcoms3d.reid/v1: matches per shot change
HUMANS_PEOPLE = "humans/people.json"  # sitcoms3d.people/v1: tracks and heights
HUMANS_REPORT = "humans/report.json"
HUMANS_MESHES_PREFIX = "humans/meshes/"  # <image_name>/person_<track>_det<detection>.obj, world coordinates
EXPORT_HUMAN_DATA = "exports/sitcoms3d/human_data.json"
EXPORT_HUMAN_PAIRS = "exports/sitcoms3d/human_pairs.json"
