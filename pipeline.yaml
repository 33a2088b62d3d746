# The default fpgs-flow pipeline: the embedded synthetic town (generated on
# first use from data_manifests/sample_city.yaml), split into 2x2 blocks,
# reconstructed block by block, merged, given a semantic field, and restyled
# feed-forward from the dataset's reference photos (sunset, winter, night).
# Then rendered, evaluated against a 2D per-frame baseline and the palette
# ground truth, and summarised in report/index.html.
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow run pipeline.yaml
workspace: workspace/run
dataset: data_manifests/sample_city.yaml

stages:
  - name: ingest
    uses: ingest

  - name: partition
    uses: partition
    inputs: {manifest: ingest.manifest}
    params: {grid: [2, 2]}

  - name: reconstruct
    uses: reconstruct
    partition: block
    inputs: {manifest: ingest.manifest, blocks: partition.blocks}
    # the INRIA recipe compressed to fit the sample's time budget (no opacity
    # reset: with few iterations there is no time to recover from one)
    params: {iterations: 800, sh_increase_every: 200, densify_from: 100, densify_every: 100, densify_until: 650,
             opacity_reset_every: 0, sky_points: 2000}

  - name: merge
    uses: merge
    inputs: {blocks: partition.blocks, stores: reconstruct.store}

  # semantic field: per-class embeddings from the label maps (exact and
  # offline; set encoder.name: dino_vits8 with its weights for DINO)
  - name: features
    uses: features
    inputs: {manifest: ingest.manifest}
    params: {encoder: {name: labels}}

  - name: autoencoder
    uses: autoencoder
    inputs: {features: features}
    # label features compress easily: fewer, smaller steps than the paper's 5 epochs
    params: {epochs: 2, min_steps: 120, max_pixels_per_step: 2048}

  - name: lift
    uses: lift
    inputs: {gaussians: merge.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}
    params: {method: average}

  # what depends only on the scene, computed once for every style
  - name: scene_cache
    uses: style_scene_cache
    inputs: {store: lift.store, autoencoder: autoencoder}

  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {encoder: {name: labels}, clusters: 10}

  - name: stylize
    uses: stylize
    partition: style
    inputs: {store: lift.store, dictionary: dictionary, scene_cache: scene_cache}
    # official temperature and iterations; content statistics matched per
    # semantic part (content_stats: global is the official code's choice)
    params: {iterations: 2, temperature: 100, content_stats: matched}

  - name: render_original
    uses: render
    partition: none
    inputs: {store: lift.store, manifest: ingest.manifest}

  - name: render_stylized
    uses: render
    partition: style
    inputs: {store: stylize.store, manifest: ingest.manifest}

  - name: baseline2d
    uses: baseline2d
    partition: style
    inputs: {views: render_original.views, dictionary: dictionary, autoencoder: autoencoder}
    params: {content_stats: matched}  # the same transfer as the 3D stylize stage

  - name: evaluate
    uses: evaluate
    partition: style
    inputs: {original: render_original, stylized: render_stylized, baseline: baseline2d, autoencoder: autoencoder}

  - name: report
    uses: report
    inputs: {evaluation: evaluate, original: render_original, stylized: render_stylized, baseline: baseline2d, heatmaps: lift.debug,
             scene: merge.store, manifest: ingest.manifest}  # the still of the viewer's opening view, framed by the cameras

publish:
  report: report.report
  outputs/scene.ply: merge.scene.ply
  outputs/stylized_{style}.ply: stylize.scene.ply
  outputs/blocks.png: partition.blocks.png

# two dask workers of one thread each: the four blocks train two at a time
scheduler:
  workers: 2
  retries: 0
