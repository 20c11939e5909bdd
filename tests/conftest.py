"""Shared test helpers: where the shared fixtures live, and skips with a clear reason when they are absent."""
from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED = REPO_ROOT.parent / "shared"
DP_FIXTURES = SHARED / "fixtures" / "diffusion_planner"
OFFICIAL_FEATURES = SHARED / "fixtures" / "official_features"


def require_path(path: Path) -> Path:
    """Skip the calling test (with the reason) when a shared fixture is not beside the repository."""
    if not path.exists():
        pytest.skip(f"shared fixture {path} is absent (expected ../shared beside the repository)")
    return path


@pytest.fixture(scope="session")
def synthetic_tiny(tmp_path_factory) -> Path:
    """The root of a tiny generated synthetic dataset (`rapid generate-data --size tiny`), written once per session."""
    from rapid_planner.data.synthetic.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("synthetic_tiny") / "data"
    generate(GenerateConfig.preset("tiny"), root, progress=False)
    return root


@pytest.fixture(scope="session")
def official_mini():
    """The reader's dataset of the official_features mini split (shared fixture; skipped when absent)."""
    from rapid_planner.data.scene_builder import NuPlanDataset

    data = require_path(OFFICIAL_FEATURES / "data")
    return NuPlanDataset(data, data / "maps", "mini")

