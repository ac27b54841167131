"""Synthetic TV episodes with ground truth: a textured room, moving person occluders, calibrated cameras."""

from shared.synthetic.episode import (SceneFile, OccluderFrame, SyntheticEpisode, SyntheticEpisodeConfig,
                                      generate_episode, load_scene_file, load_static_scene)
from shared.synthetic.occluders import PersonPose, PersonShape, intersect_person, person_primitives
from shared.synthetic.render import PinholeCamera, RenderResult, SceneRenderer
from shared.synthetic.scene import Box, Face, StaticScene, make_living_room

__all__ = [
    "Box", "Face", "OccluderFrame", "PersonPose", "PersonShape", "PinholeCamera", "RenderResult", "SceneFile",
    "SceneRenderer", "StaticScene", "SyntheticEpisode", "SyntheticEpisodeConfig", "generate_episode",
    "intersect_person", "load_scene_file", "load_static_scene", "make_living_room",
    "person_primitives",
]
