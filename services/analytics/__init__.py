"""Analytics on a reconstructed episode: gaze (who looks at whom, across cuts) and cinematography (field of view,
camera height and tilt, shot scale, camera movement, per-episode statistics and plots)."""
