"""Evaluation-only code (metrics, synthetic ground truth) used by bench/ and tests/, not by the product."""
