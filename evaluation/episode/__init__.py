"""Scoring a pipeline result against a generated episode's truth (shared/contracts/synthetic_truth.py)."""

from evaluation.episode.score import EpisodeScore, score_episode

__all__ = ["EpisodeScore", "score_episode"]
