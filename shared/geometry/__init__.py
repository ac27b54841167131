from shared.geometry.conventions import OPENCV_TO_OPENGL, opencv_to_opengl_c2w, opengl_to_opencv_c2w
from shared.geometry.similarity import Similarity, apply_similarity, umeyama
from shared.geometry.camera_metrics import CameraErrors, compare_camera_files, compare_cameras, rotation_angle_deg

__all__ = [
    "OPENCV_TO_OPENGL", "opencv_to_opengl_c2w", "opengl_to_opencv_c2w", "Similarity", "apply_similarity",
    "umeyama", "CameraErrors", "compare_cameras", "compare_camera_files", "rotation_angle_deg",
]
