"""Human fitting: 3D bodies of every person in every registered frame, one identity per person.

stage.py (the stage: SPEC, main) reads through inputs.py, decides who is who in identity.py (tracks,
shot changes, re-ID with reid.py), orders the fits in scheduling.py and writes documents.py (+ exports.py).
body/ holds the body models behind one interface, fit/ the fitter (problem, energy terms, solvers,
initial roots, multi-shot and monocular fits), keypoints/ the 2D front end; config.py the options.
"""
