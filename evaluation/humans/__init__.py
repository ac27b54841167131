"""Scores and synthetic ground truth for the humans benchmarks and tests."""
