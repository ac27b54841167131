"""Pydantic models that cross a boundary: files between stages, HTTP bodies, job records."""
