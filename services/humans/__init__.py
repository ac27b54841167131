"""Human fitting: 2D keypoints, the body model, multi-shot and monocular fitting, re-identification."""
