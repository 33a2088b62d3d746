"""Small projects several test files build the same way: the repository's
pipeline on a tiny manifest, and a hand-made manifest of pinhole frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def sample_pipeline(folder: Path) -> Path:
    """A copy of /pipeline.yaml in ``folder`` whose dataset is a manifest with
    one style reference (nothing is generated); returns the pipeline file."""
    ds = folder / "ds"
    (ds / "refs").mkdir(parents=True)
    (ds / "refs" / "sunset.png").write_bytes(b"not read at load time")
    (folder / "manifest.yaml").write_text(
        "name: t\nreader: colmap\nroot: ds\nsequences: ['0']\nreferences:\n  sunset: refs/sunset.png\n")
    text = (REPO / "pipeline.yaml").read_text()
    assert "dataset: data_manifests/sample_city.yaml\n" in text
    f = folder / "pipeline.yaml"
    f.write_text(text.replace("dataset: data_manifests/sample_city.yaml\n", "dataset: manifest.yaml\n"))
    return f


def pinhole_row(i: int, n_frames: int, frame_id: str, camera: str, width: int, height: int,
                fx: float, fy: float, cx: float, cy: float, cam_to_world: np.ndarray) -> dict:
    """One undistorted frame of a manifest (image and label map at
    ``images/`` and ``semantic/``, the last frame a test frame)."""
    return {"frame_id": frame_id, "sequence": "s", "camera": camera, "frame_index": i, "timestamp": None,
            "image_path": f"images/{i:03d}.png", "width": width, "height": height,
            "camera_model": "PINHOLE", "fx": fx, "fy": fy, "cx": cx, "cy": cy,
            "distortion": [], "cam_to_world": cam_to_world.flatten().tolist(),
            "split": "test" if i == n_frames - 1 else "train",
            "semantic_path": f"semantic/{i:03d}.png", "depth_path": None}


def write_frames_manifest(root: Path, rows: list[dict]) -> Path:
    """``root/manifest`` (frames.parquet, dataset.json) for the frames ``rows``
    of the one sequence ``s`` under ``root``; returns the manifest folder."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    man = root / "manifest"
    man.mkdir()
    pq.write_table(pa.Table.from_pylist(rows), man / "frames.parquet")
    (man / "dataset.json").write_text(json.dumps({"schema_version": 1, "reader": "colmap", "root": str(root),
                                                  "sequences": ["s"], "undistorted": True}))
    return man
