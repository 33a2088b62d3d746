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


def semantic_stylize(min_steps: int, lift_params: str, stylize_params: str | None = None) -> str:
    """The semantic field per sequence (labels encoder, a short autoencoder of
    ``min_steps``, lift with ``lift_params``, the scene cache), a style
    dictionary and stylize per (sequence, style) of the lifted store."""
    text = """  - {name: features, uses: features, partition: sequence, inputs: {manifest: ingest.manifest},
     params: {encoder: {name: labels}}}
  - {name: autoencoder, uses: autoencoder, partition: sequence, inputs: {features: features},
""" + f"""     params: {{epochs: 1, min_steps: {min_steps}, max_pixels_per_step: 1024}}}}
  - name: lift
    uses: lift
    partition: sequence
    inputs: {{gaussians: recon.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}}
    params: {lift_params}
""" + """  - {name: scene_cache, uses: style_scene_cache, partition: sequence, inputs: {store: lift.store, autoencoder: autoencoder}}
  - {name: dictionary, uses: style_dictionary, partition: style, params: {encoder: {name: labels}, clusters: 4}}
  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {store: lift.store, dictionary: dictionary, scene_cache: scene_cache}
"""
    return text if stylize_params is None else text + f"    params: {stylize_params}\n"
