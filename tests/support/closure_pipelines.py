"""Tiny pipelines of the built-in stages, shared by tests/faults/test_faults_closure.py
(every stage type under the read tracer) and tests/faults/test_reproducible.py (two
clean runs, byte for byte). Counts and iterations are cut to the bone: these
tests are about which files a stage reads and writes, not about quality."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from fpgs_flow.samples.city_pipelines import (
    LABEL_FEATURES,
    SUNSET,
    block_stages,
    chunked_lift,
    city_manifest,
    pipeline_head,
)

WEIGHTS = Path(__file__).resolve().parents[3] / "shared" / "weights"

#: the stages of city_pipeline between the features and the chunked lift, and after it
_CITY_MIDDLE = """\
  - name: autoencoder
    uses: autoencoder
    inputs: {features: features}
    params: {epochs: 1, min_steps: 20, pixels_per_frame: 512, max_pixels_per_step: 1024}
  - name: lift
    uses: lift
    inputs: {gaussians: merge.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}
    params: {method: average}
  - name: scene_cache
    uses: style_scene_cache
    inputs: {store: lift.store, autoencoder: autoencoder}
  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {encoder: {name: labels}, clusters: 3}
  - name: stylize
    uses: stylize
    partition: style
    inputs: {store: lift.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {iterations: 1}
  - {name: spz, uses: export_spz, partition: style, inputs: {store: stylize.store}}
  - {name: lod, uses: export_lod, partition: style, inputs: {store: stylize.store}, params: {levels: 2}}
  - {name: surfels, uses: synth_surfels, params: {gaussians: 500}}
  - name: render_original
    uses: render
    inputs: {store: lift.store, manifest: ingest.manifest}
    params: {trajectory_runs: 1, trajectory_length: 3}
  - name: render_stylized
    uses: render
    partition: style
    inputs: {store: stylize.store, manifest: ingest.manifest}
    params: {trajectory_runs: 1, trajectory_length: 3}
  - name: baseline2d
    uses: baseline2d
    partition: style
    inputs: {views: render_original.views, dictionary: dictionary, autoencoder: autoencoder}
  - name: evaluate
    uses: evaluate
    partition: style
    inputs: {original: render_original, stylized: render_stylized, baseline: baseline2d, autoencoder: autoencoder}
  - name: report
    uses: report
    inputs: {evaluation: evaluate, original: render_original, stylized: render_stylized, baseline: baseline2d,
             heatmaps: lift.debug, scene: merge.store}
  - name: index_scene
    uses: index_scene
    inputs: {store: merge.store, blocks: partition.blocks}
    params: {chunk_rows: 256}
"""
_CITY_END = """\
  - name: render_chunks
    uses: render
    partition: chunk
    inputs: {store: lift.store, manifest: ingest.manifest}
    params: {trajectory_runs: 0}
  - name: render_collected
    uses: collect_views
    inputs: {views: render_chunks}
  - name: stylized_chunks
    uses: render
    partition: chunk_style
    inputs: {store: stylize.store, manifest: ingest.manifest}
    params: {trajectory_runs: 0, render_latents: false}
  - name: stylized_collected
    uses: collect_views
    partition: style
    inputs: {views: stylized_chunks}
  - name: evaluate_chunks
    uses: evaluate_views
    partition: chunk_style
    inputs: {original: render_collected, stylized: stylized_collected}
  - name: evaluate_collected
    uses: collect_evaluation
    partition: style
    inputs: {parts: evaluate_chunks, original: render_collected, stylized: stylized_collected}
  - name: semantics_chunks
    uses: evaluate_semantics
    partition: chunk
    inputs: {original: render_chunks, autoencoder: autoencoder}
  - name: semantics
    uses: collect_semantics
    inputs: {parts: semantics_chunks}
"""


def city_pipeline(workspace: str = "ws", threads: int = 1) -> str:
    """The sample pipeline's graph (blocks, semantics, a style, the 2D baseline,
    evaluation, report) and the city-scale one's view chunks (index, lift in
    view parts, chunked renders joined, chunked evaluations collected)."""
    return (pipeline_head(workspace, extra=SUNSET + "view_chunks: 2\n")
            + block_stages("iterations: 10, densify_from: 5, densify_every: 5, densify_until: 8, sh_degree: 0, sky_points: 50")
            + LABEL_FEATURES + _CITY_MIDDLE + chunked_lift("index_scene.store", name="lift_blocks") + _CITY_END
            + f"scheduler: {{workers: 0, threads_per_task: {threads}}}\n")


#: a scene trained elsewhere (a .ply beside the dataset manifest), imported
SCENE = """\
workspace: {workspace}
dataset: city_scene.yaml
stages:
  - {{name: ingest, uses: ingest}}
  - name: import_scene
    uses: import_scene
    inputs: {{manifest: ingest.manifest}}
    # a 10-iteration scene does not beat the views' mean colour: the check runs, its bar is lowered
    params: {{registration_views: 2, min_gain_db: -20}}
scheduler: {{workers: 0}}
"""

#: the drive generated by a stage, ingested from its output and reconstructed in 4D
DRIVE_SEQUENCE = "2013_05_28_drive_0000_sync"
DRIVE = """\
workspace: {workspace}
stages:
  - {{name: synth, uses: synth, params: {{kind: drive, size: tiny}}}}
  - name: ingest
    uses: ingest
    inputs: {{dataset: synth.dataset}}
    params: {{reader: kitti360, sequences: ['{sequence}'], test_every: 4}}
  - name: recon
    uses: reconstruct_4d
    partition: none
    inputs: {{manifest: ingest.manifest}}
    params: {{iterations: 5, sh_degree: 0, densify_from: 1000, random_points_per_box: 50, checkpoint_every: 0}}
  - name: frames
    uses: render_frames
    partition: none
    inputs: {{store: recon.store, boxes: recon, manifest: ingest.manifest}}
    params: {{frames: "4:5"}}
scheduler: {{workers: 0}}
"""


#: a drive from its dataset manifest (drive_ds/, the tiny drive), cut into
#: segments reconstructed apart and merged, written out as an augmented
#: KITTI-360 tree
DRIVE_MANIFEST = "name: tiny_drive\nreader: kitti360\nroot: drive_ds\nsequences: ['{sequence}']\ntest_every: 4\n"
DRIVE_SEGMENTS = """\
workspace: {workspace}
dataset: drive_manifest.yaml
view_chunks: 2
stages:
  - {{name: ingest, uses: ingest, partition: sequence}}
  - name: segments
    uses: segment_drive
    inputs: {{manifest: ingest.manifest}}
    params: {{length_frames: 4, overlap_frames: 1}}
  - name: recon
    uses: reconstruct_4d
    partition: sequence_segment
    inputs: {{manifest: ingest.manifest, segments: segments}}
    params: {{iterations: 5, sh_degree: 0, densify_from: 1000, random_points_per_box: 50, checkpoint_every: 0}}
  - name: merged
    uses: merge_segments
    inputs: {{segments: segments, stores: recon.store, boxes: recon, manifest: ingest.manifest}}
  - name: aug_frames
    uses: augment_frames
    partition: sequence_chunk
    inputs: {{store: merged.store, boxes: merged, manifest: ingest.manifest}}
  - name: augmented
    uses: augment_dataset
    partition: sequence
    inputs: {{frames: aug_frames.frames, manifest: ingest.manifest}}
scheduler: {{workers: 0}}
"""


def c_readers() -> list[tuple[object, str]]:
    """The readers in C++ the stages call, for readtrace.enable (they raise no audit event themselves)."""
    import cv2
    import pyarrow.parquet as pq

    return [(cv2, "imread")] + [(pq, name) for name in ("read_table", "read_metadata", "read_schema")]


def city_project(folder: Path, city: Path, workspace: str = "ws", threads: int = 1) -> Path:
    """``folder`` with a copy of the tiny city and CITY as pipeline.yaml."""
    if not (folder / "ds").exists():
        shutil.copytree(city, folder / "ds")
    (folder / "city.yaml").write_text(city_manifest())
    path = folder / f"{workspace}.yaml"
    path.write_text(city_pipeline(workspace, threads))
    return path


def artifact_files(workspace: Path) -> dict[str, tuple[str, str]]:
    """``stage/partition/relpath`` -> (key, sha256) of every file under the
    workspace's artifacts but their ``_meta.json`` (the build's own facts)."""
    out: dict[str, tuple[str, str]] = {}
    root = workspace / "artifacts"
    for f in sorted(root.rglob("*")):
        if f.is_file() and f.name != "_meta.json":
            stage, label, key, *rest = f.relative_to(root).parts
            out["/".join([stage, label, *rest])] = (key, hashlib.sha256(f.read_bytes()).hexdigest())
    return out
