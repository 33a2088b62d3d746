"""Shared test setup (moved from the test modules that first needed it)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from support.sample_projects import sample_pipeline


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    """The repository's pipeline on a tiny manifest; returns the folder."""
    sample_pipeline(tmp_path)
    return tmp_path


def _with_param(folder: Path, stage: str, key: str, value: object) -> Path:
    """The sample pipeline with one stage's params[key] (or scheduler[key]) set to ``value``."""
    data = yaml.safe_load((folder / "pipeline.yaml").read_text())
    if stage == "scheduler":
        data["scheduler"][key] = value
    else:
        st = next(s for s in data["stages"] if s["name"] == stage)
        st.setdefault("params", {})[key] = value
    out = folder / "pipeline.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))
    return out
