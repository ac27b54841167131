"""A source frame where the detector missed everybody (nobody fitted, an empty person mask) in a shot that has
people elsewhere is not trusted as person-free (default demo, shot003_00: its empty mask gave people back)."""

from __future__ import annotations

from types import SimpleNamespace as NS

from services.editing.episode import missed_frames


def test_an_empty_frame_in_a_peopled_shot_is_missed_and_an_empty_shot_is_not():
    cams = NS(frames=[NS(image_name=n, shot=s) for n, s in
                      (("a0", "a"), ("a1", "a"), ("b0", "b"), ("b1", "b"), ("c0", None))])
    people = {"a0": 0, "a1": 2, "b0": 0, "b1": 0, "c0": 0}
    humans = NS(frames=[NS(image_name=n, people=[object()] * k) for n, k in people.items()])
    assert missed_frames(cams, humans) == {"a0"}
    assert missed_frames(cams, None) == set()
