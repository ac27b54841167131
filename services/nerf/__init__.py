"""NeRF-W dense structure of the static TV set: view selection, a hash-grid NeRF-W, training, export.

Model space: the scene box's centre maps to the origin and its longest half-side to 1, so the
box lies inside [-1, 1]^3 (isotropic scale, see `scene_box.SceneBox`). All rays, samples and
occupancy cells live in model space; `export` converts back to world units.
"""
