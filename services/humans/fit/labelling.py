"""Left/right labellings of a 2D detection: the mirrored one (skeleton.FLIP), and when trying it says something.

A detector can label the person's left side as right (BlazePose on a back view, say). Fitting both
labellings and keeping the better one (monocular.py, multishot.py) mends it; these helpers say what
the other labelling is and where the comparison carries evidence.
"""

from __future__ import annotations

import numpy as np

from services.humans import skeleton
from shared.contracts.keypoints import PersonKeypoints


def mirror(person: PersonKeypoints) -> PersonKeypoints:
    """The same detection with its left and right labels swapped."""
    flip = list(skeleton.FLIP)
    return person.model_copy(update={"joints": np.asarray(person.joints, float)[flip].tolist(),
                                     "confidence": np.asarray(person.confidence, float)[flip].tolist()})


def face_seen(person: PersonKeypoints) -> bool:
    """Whether any face joint is seen: without one, the mirrored labelling of a view is the same body
    turned round, as good a fit, and comparing the two says nothing."""
    return bool((person.conf()[list(skeleton.FACE)] > 0).any())


def side_view(person: PersonKeypoints, ratio: float) -> bool:
    """Facing ambiguous: the 2D shoulders narrower than `ratio` times the torso's length (or not both seen)."""
    xy, seen = person.xy(), person.conf() > 0
    ls, rs, lh, rh = skeleton.TORSO
    if not (seen[ls] and seen[rs]):
        return True
    if not (seen[lh] and seen[rh]):
        return False
    length = np.linalg.norm(0.5 * (xy[ls] + xy[rs]) - 0.5 * (xy[lh] + xy[rh]))
    return bool(np.linalg.norm(xy[ls] - xy[rs]) < ratio * length)
