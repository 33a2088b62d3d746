# City scale (issue 19): a scene trained elsewhere (here the surfel stand-in
# of data_manifests/city_large.yaml: 3M Gaussians of the large synthetic
# town, 624 views) imported without training, indexed in space, given a
# semantic field block by block, restyled for sunset, winter and night,
# rendered, evaluated against the 2D baseline and summarised in
# report_city_large/index.html. No stage holds the whole scene as tensors
# except import_scene's registration check.
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow run pipeline_city_large.yaml
workspace: workspace/city_large
dataset: data_manifests/city_large.yaml
# lift_views, render, baseline2d, evaluate and evaluate_semantics split their views into this many parallel tasks
view_chunks: 8

stages:
  - name: ingest
    uses: ingest

  # the trained scene (the manifest's scene: block) as a Gaussian store,
  # checked against the training cameras
  - name: import_scene
    uses: import_scene
    inputs: {manifest: ingest.manifest}

  # blocks on the ground plane, edges at quantiles of the SfM points
  - name: partition
    uses: partition
    inputs: {manifest: ingest.manifest}
    params: {grid: [3, 3], edges: point_quantiles}

  # rows sorted by (block, Morton code), with the bounds of every row block:
  # a view or a block reads only the rows it needs
  - name: index_scene
    uses: index_scene
    inputs: {store: import_scene.store, blocks: partition.blocks}

  - name: features
    uses: features
    inputs: {manifest: ingest.manifest}
    params: {encoder: {name: labels}}

  - name: autoencoder
    uses: autoencoder
    inputs: {features: features}
    params: {epochs: 2, min_steps: 120, max_pixels_per_step: 2048}

  # the training views in view_chunks parallel parts, each view encoded and
  # rendered once: per Gaussian, its render-weighted latent sums
  - name: lift_views
    uses: lift_views
    partition: chunk
    inputs: {gaussians: index_scene.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}

  # one task per block: the block's rows averaged from the sums of every part
  - name: lift
    uses: lift
    partition: block
    inputs: {gaussians: index_scene.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder,
             sums: lift_views.sums}
    params: {method: average, debug: false}

  # the lifted blocks as one store, re-indexed
  - name: lift_merge
    uses: merge
    inputs: {blocks: partition.blocks, stores: lift.store}

  - name: scene_cache
    uses: style_scene_cache
    inputs: {store: lift_merge.store, autoencoder: autoencoder}

  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {encoder: {name: labels}, clusters: 10}

  - name: stylize
    uses: stylize
    partition: style
    inputs: {store: lift_merge.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {iterations: 2, temperature: 100, content_stats: matched}

  # the 78 test views (and a trajectory run), read view by view through the
  # spatial index, in view_chunks parallel tasks joined by collect_views
  - name: render_original_chunks
    uses: render
    partition: chunk
    inputs: {store: lift_merge.store, manifest: ingest.manifest}

  - name: render_original
    uses: collect_views
    inputs: {views: render_original_chunks}

  - name: render_stylized_chunks
    uses: render
    partition: chunk_style
    inputs: {store: stylize.store, manifest: ingest.manifest}
    params: {render_latents: false}  # the semantics are the original render's

  - name: render_stylized
    uses: collect_views
    partition: style
    inputs: {views: render_stylized_chunks}

  - name: baseline2d_chunks
    uses: baseline2d
    partition: chunk_style
    inputs: {views: render_original_chunks.views, dictionary: dictionary, autoencoder: autoencoder}
    params: {content_stats: matched}

  - name: baseline2d
    uses: collect_views
    partition: style
    inputs: {views: baseline2d_chunks}

  # per style and view chunk: the warp errors of every N-th pair, palette
  # ground truth and content of every N-th test view, their pooled colours;
  # per style, the chunks summed up into the metrics (style fidelity too)
  - name: evaluate_chunks
    uses: evaluate_views
    partition: chunk_style
    inputs: {original: render_original, stylized: render_stylized, baseline: baseline2d}

  - name: evaluate
    uses: collect_evaluation
    partition: style
    inputs: {parts: evaluate_chunks, original: render_original, stylized: render_stylized}

  # the lifted field's semantic accuracy, once for every style: the class
  # confusions of the original render's chunks, added up
  - name: evaluate_semantics_chunks
    uses: evaluate_semantics
    partition: chunk
    inputs: {original: render_original_chunks, autoencoder: autoencoder}

  - name: evaluate_semantics
    uses: collect_semantics
    inputs: {parts: evaluate_semantics_chunks}

  - name: report
    uses: report
    inputs: {evaluation: evaluate, original: render_original, stylized: render_stylized, baseline: baseline2d,
             scene: lift_merge.store, manifest: ingest.manifest, semantics: evaluate_semantics}

publish:
  report_city_large: report.report
  outputs/city_large_blocks.png: partition.blocks.png

# two dask workers: view chunks, blocks and styles run two at a time, and a
# task alone (the autoencoder, the merge) takes both cores
scheduler:
  workers: 2
  threads_per_task: share
  retries: 0
