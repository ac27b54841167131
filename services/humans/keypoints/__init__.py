"""2D keypoints: the detections model (io.py: OpenPose/COCO parsing), BlazePose (mediapipe.py), and where a
frame's keypoints come from (sources.py)."""
