"""The demo's table lists the NeRF stage's render times beside its training time (nerf/training.json)."""

from __future__ import annotations

from services.cli.demo import nerf_time_rows
from shared.contracts import artifacts as keys
from shared.contracts.scene import NerfTraining, RenderTimes


def test_render_times_are_listed_beside_training_as_a_share_of_it(tmp_path):
    assert nerf_time_rows(tmp_path) == []  # no NeRF stage ran
    (tmp_path / "nerf").mkdir()
    training = NerfTraining(steps=300, train_seconds=60.0, final_psnr=20.0, stopped_by="max_steps",
                            renders=RenderTimes(heldout_views=2, heldout_pixels=16000, heldout_seconds=3.0,
                                                orbit_frames=24, orbit_size=(160, 90), orbit_seconds=12.0, threads=1))
    (tmp_path / keys.NERF_TRAINING).write_text(training.model_dump_json())
    rows = {name: value for _, name, value in nerf_time_rows(tmp_path)}
    assert rows == {"NeRF training (300 steps, shared machine)": "60 s",
                    "NeRF held-out renders (2 views)": "3.0 s (5 % of training)",
                    "NeRF orbit video (24 frames, 160x90)": "12.0 s (20 % of training)"}
