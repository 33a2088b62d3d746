"""The tiny drive's 4D pipelines shared by the tests of tests/dynamic/: its
dataset manifest is ``drive.yaml`` beside the pipeline, styles in ``styles/``."""

from __future__ import annotations


def drive_head(iterations: int, settings: str = "") -> str:
    """Ingest and a short 4D reconstruction (``recon``) per sequence;
    ``settings``: top-level lines put before the stages."""
    return f"""workspace: ws
dataset: drive.yaml
styles: styles
{settings}stages:
  - {{name: ingest, uses: ingest, partition: sequence}}
  - name: recon
    uses: reconstruct_4d
    partition: sequence
    inputs: {{manifest: ingest.manifest}}
    params: {{iterations: {iterations}, sh_degree: 0, densify_from: 1000, random_points_per_box: 100, checkpoint_every: 0}}
"""


def stylized_frames(frames_params: str) -> str:
    """A style dictionary, stylize per (sequence, style) without semantics,
    and render_frames of the stylised store with ``frames_params``."""
    return """  - {name: dictionary, uses: style_dictionary, partition: style, params: {semantic: false}}
  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {store: recon.store, dictionary: dictionary}
    params: {semantic: false}
  - name: frames
    uses: render_frames
    partition: sequence_style
    inputs: {store: stylize.store, boxes: recon, manifest: ingest.manifest}
""" + f"    params: {frames_params}\n"
