"""Shared fixtures: synthetic datasets generated once per test session."""

from __future__ import annotations

import pytest

# fixtures shared across the test packages (tests/support/ is on the path)
pytest_plugins = ["support.walls", "support.sample_pipeline", "support.os_faults", "support.splat_transform"]


@pytest.fixture(scope="session")
def tiny_city(tmp_path_factory):
    """Root of the synthetic city, size tiny (COLMAP layout), seed 0."""
    from fpgs_flow.samples.city import generate_city

    root = tmp_path_factory.mktemp("datasets") / "tiny_city"
    generate_city(root, "tiny", 0)
    return root


@pytest.fixture(scope="session")
def tiny_drive(tmp_path_factory):
    """Root of the synthetic drive, size tiny (KITTI-360 layout), seed 0."""
    from fpgs_flow.samples.drive import generate_drive

    root = tmp_path_factory.mktemp("datasets") / "tiny_drive"
    generate_drive(root, "tiny", 0)
    return root
