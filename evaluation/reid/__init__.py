"""Re-identification baselines that use no 3D (evaluation only)."""
