"""The gaze bench's target outcomes (bench/apps/gaze.py): which way a wrong pick went."""

from bench.apps.gaze import target_outcome, target_table


def _row(hit, truth="person", target="person", offscreen=False, actor=1, visible=True):
    return {"hit": hit, "truth_target": truth, "target": target, "target_offscreen": offscreen,
            "target_track_actor": actor, "visible_face": visible}


def test_target_outcomes_name_the_way_a_pick_went_wrong():
    assert target_outcome(_row(True)) == "right"
    assert target_outcome(_row(False, target="set")) == "picked set"
    assert target_outcome(_row(False, offscreen=True)) == "picked another person (off screen)"
    assert target_outcome(_row(False, actor=None)) == "picked a track of no actor (on screen)"
    assert target_outcome(_row(False, truth="object")) == "picked a person (on screen)"


def test_target_table_counts_only_rows_with_a_true_target():
    rows = [_row(True), _row(True), _row(None), _row(False, visible=False, offscreen=True)]
    assert target_table(rows) == [
        {"visible_face": False, "truth_target": "person", "outcome": "picked another person (off screen)", "n": 1},
        {"visible_face": True, "truth_target": "person", "outcome": "right", "n": 2}]
