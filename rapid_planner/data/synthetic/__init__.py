"""A synthetic town written in the real nuPlan format (sqlite logs + GPKG map): `rapid generate-data`."""
