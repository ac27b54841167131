"""A source frame where the detector missed everybody (nobody fitted, an empty person mask) in a shot that has
people elsewhere is not trusted as person-free (default demo, shot003_00: its empty mask gave people back)."""

from __future__ import annotations

from types import SimpleNamespace as NS

from services.editing.episode import absent_track_boxes, missed_frames


def test_an_empty_frame_in_a_peopled_shot_is_missed_and_an_empty_shot_is_not():
    cams = NS(frames=[NS(image_name=n, shot=s) for n, s in
                      (("a0", "a"), ("a1", "a"), ("b0", "b"), ("b1", "b"), ("c0", None))])
    people = {"a0": 0, "a1": 2, "b0": 0, "b1": 0, "c0": 0}
    humans = NS(frames=[NS(image_name=n, people=[object()] * k) for n, k in people.items()])
    assert missed_frames(cams, humans) == {"a0"}
    assert missed_frames(cams, None) == set()


def _person(track: int, x0: float) -> NS:
    return NS(track_id=track, box=NS(x0=x0, y0=0.0, x1=x0 + 10.0, y1=20.0))


def test_a_track_fitted_before_and_after_a_frame_but_not_in_it_gives_its_boxes_there():
    names = [f"a{k}" for k in range(5)]
    cams = NS(frames=[NS(image_name=n, shot="a") for n in names] + [NS(image_name="b0", shot="b")])
    cams.by_name = lambda: {f.image_name: f for f in cams.frames}
    tracks = {"a0": [(1, 0.0), (2, 50.0)], "a1": [(1, 2.0)], "a2": [(1, 4.0), (2, 54.0), (3, 90.0)],
              "a3": [(1, 6.0), (3, 92.0)], "a4": [(1, 8.0)], "b0": [(2, 0.0)]}
    humans = NS(frames=[NS(image_name=n, people=[_person(t, x) for t, x in ps]) for n, ps in tracks.items()])
    # a1 missed track 2 (fitted in a0 and a2): its boxes from both; track 3 began after a1 (one side only)
    assert absent_track_boxes(cams, humans, "a1") == [(50.0, 0.0, 60.0, 20.0),
                                                      (54.0, 0.0, 64.0, 20.0)]
    assert absent_track_boxes(cams, humans, "a2") == []
    # the shot's last frame: track 3, fitted in the frame before it, was missed there; track 2 (two frames back) not
    assert absent_track_boxes(cams, humans, "a4") == [(92.0, 0.0, 102.0, 20.0)]
    assert absent_track_boxes(cams, None, "a1") == [] and absent_track_boxes(cams, humans, "b0") == []
