"""Gaze: the fitted head's forward axis as a 3D ray (head_pose.py), what it meets (targets.py), per-shot
"looks at" rows and the ray followed across a cut (episode.py)."""
