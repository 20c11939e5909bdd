"""Planar geometry (a leaf package): angle wrap, ego / global frames, oriented boxes and their overlap tests,
polylines, point-in-polygon."""
