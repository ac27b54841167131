"""The fitter: problem and layout (problem.py), energy terms (terms.py), solvers (solvers.py),
initial roots and heading search (init.py), and the multi-shot and monocular fits built on them."""
