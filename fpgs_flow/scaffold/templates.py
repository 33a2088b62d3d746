"""The stage lists that ``fpgs-flow init`` writes (see
:mod:`fpgs_flow.scaffold.project`): the repository's ``pipeline.yaml`` and
``pipeline_drive.yaml`` with the semantic field on or off and the scene
reconstructed or imported."""

from __future__ import annotations


def _scene_source(imported: bool, preset: dict[str, str]) -> tuple[str, str]:
    """(stages that make the scene, the reference to its Gaussian store)."""
    if imported:
        return ("""\
  # the scene trained elsewhere (the data manifest's scene: block), mapped
  # into the dataset frame; refused when it does not line up with the images
  - name: import_scene
    uses: import_scene
    inputs: {manifest: ingest.manifest}
""", "import_scene.store")
    return (f"""\
  # blocks of about 200 cameras, reconstructed one task each, then merged
  - name: partition
    uses: partition
    inputs: {{manifest: ingest.manifest}}
    params: {{cameras_per_block: 200}}

  - name: reconstruct
    uses: reconstruct
    partition: block
    inputs: {{manifest: ingest.manifest, blocks: partition.blocks}}
    params: {preset["reconstruct"]}

  - name: merge
    uses: merge
    inputs: {{blocks: partition.blocks, stores: reconstruct.store}}
""", "merge.store")


def _semantic_field(gaussians: str, encoder: str, preset: dict[str, str], partition: str = "") -> str:
    part = f"    partition: {partition}\n" if partition else ""
    return f"""\
  # the semantic field: per-pixel features, their autoencoder, lifted onto the Gaussians
  - name: features
    uses: features
{part}    inputs: {{manifest: ingest.manifest}}
    params: {{encoder: {encoder}}}

  - name: autoencoder
    uses: autoencoder
{part}    inputs: {{features: features}}
    params: {preset["autoencoder"]}

  - name: lift
    uses: lift
{part}    inputs: {{gaussians: {gaussians}, manifest: ingest.manifest, features: features, autoencoder: autoencoder}}
    params: {{method: average}}
"""


def _dictionary_stage(encoder: str, on: bool) -> str:
    """The per-style dictionary stage (semantic with ``encoder``, or one global row)."""
    params = f"{{encoder: {encoder}, clusters: 10}}" if on else "{semantic: false}"
    return f"""\
  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {params}
"""


def scene_pipeline(semantic: str, encoder: str, preset: dict[str, str], *, imported: bool, title: str) -> str:
    """COLMAP / nerfstudio: one static scene, stylised per style, evaluated, reported."""
    make, scene = _scene_source(imported, preset)
    on = semantic != "off"
    store = "lift.store" if on else scene
    ae = ", autoencoder: autoencoder" if on else ""
    text = "stages:\n  - name: ingest\n    uses: ingest\n\n" + make + "\n"
    if on:
        text += _semantic_field(scene, encoder, preset) + "\n"
    text += f"""\
  # what depends only on the scene, computed once for every style
  - name: scene_cache
    uses: style_scene_cache
    inputs: {{store: {store}{ae}}}

{_dictionary_stage(encoder, on)}
  - name: stylize
    uses: stylize
    partition: style
    inputs: {{store: {store}, dictionary: dictionary, scene_cache: scene_cache}}
    params: {{temperature: 100, content_stats: matched{"" if on else ", semantic: false"}}}

  - name: render_original
    uses: render
    inputs: {{store: {store}, manifest: ingest.manifest}}

  - name: render_stylized
    uses: render
    partition: style
    inputs: {{store: stylize.store, manifest: ingest.manifest}}

  - name: baseline2d
    uses: baseline2d
    partition: style
    inputs: {{views: render_original.views, dictionary: dictionary{ae}}}
    params: {{content_stats: matched{"" if on else ", semantics: none"}}}

  - name: evaluate
    uses: evaluate
    partition: style
    inputs: {{original: render_original, stylized: render_stylized, baseline: baseline2d{ae}}}
    params: {{semantic_encoder: {"labels" if semantic == "labels" else "other"}}}

  - name: report
    uses: report
    inputs: {{evaluation: evaluate, original: render_original, stylized: render_stylized, baseline: baseline2d{
        ", heatmaps: lift.debug" if on else ""}}}
    params: {{title: {title}}}

publish:
  report: report.report
  outputs/stylized_{{style}}.ply: stylize.scene.ply
"""
    if not imported:
        text += "  outputs/scene.ply: merge.scene.ply\n"
    return text


def drive_pipeline(semantic: str, encoder: str, preset: dict[str, str]) -> str:
    """KITTI-360: per-sequence 4D reconstruction, stylised per (sequence,
    style) and rendered as frames + mp4 (``fpgs-flow batch-stylize``)."""
    on = semantic != "off"
    store = "lift.store" if on else "reconstruct.store"
    text = f"""\
stages:
  - name: ingest
    uses: ingest
    partition: sequence

  - name: reconstruct
    uses: reconstruct_4d
    partition: sequence
    inputs: {{manifest: ingest.manifest}}
    params: {preset["reconstruct_4d"]}

"""
    if on:
        text += _semantic_field("reconstruct.store", encoder, preset, "sequence") + "\n"
    text += f"""\
  - name: scene_cache
    uses: style_scene_cache
    partition: sequence
    inputs: {{store: {store}{", autoencoder: autoencoder" if on else ""}}}

{_dictionary_stage(encoder, on)}
  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {{store: {store}, dictionary: dictionary, scene_cache: scene_cache}}
    params: {{temperature: 100, content_stats: matched, zero_sh_rest: true{"" if on else ", semantic: false"}}}

  - name: frames
    uses: render_frames
    partition: sequence_style
    inputs: {{store: stylize.store, boxes: reconstruct, manifest: ingest.manifest}}
    params: {{frames: all, camera: "00", fps: 10, sh_degree: 0}}

publish:
  outputs/{{sequence}}/{{style}}.mp4: frames.video.mp4
  outputs/{{sequence}}/{{style}}.ply: frames.scene.ply
"""
    return text
