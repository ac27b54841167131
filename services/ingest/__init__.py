"""Ingest: an episode folder (images and/or videos, optional episode.json) into frames, person masks and frames.json."""
