"""The one error type of the nuPlan data layer: bad input names the file and the problem."""
from __future__ import annotations

from pathlib import Path
from typing import Union


class NuPlanDataError(Exception):
    """A nuPlan log DB, map GPKG or maps JSON is missing, corrupt or inconsistent (message: '<file>: <problem>')."""

    def __init__(self, path: Union[str, Path], problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
