"""Leaf package: boxes, polygon tests, ego / global frames, angle wrap — the one place for each."""
