"""Edits of one frame from the 3D (person removal, object insertion) and the fitted people drawn into any view."""
