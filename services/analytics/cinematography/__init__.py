"""Cinematography: per-frame camera figures (camera.py), shot scale (shot_scale.py), per-shot and per-episode
statistics (episode.py), PNG plots (plots.py)."""
