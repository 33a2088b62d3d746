# The long drive (1,000 posed frames x cameras 00/01 at 704x188) with its 4D
# scene imported, 3 styles, written out as augmented KITTI-360 trees: the
# stages of pipeline_drive_imported.yaml plus index_scene, without
# render_frames (a video per camera is optional; augment_frames renders every
# posed frame of both cameras, each reading only what its camera sees). Make the stand-in first (data_manifests/sample_drive_long_imported.yaml
# says how), then
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow run pipeline_drive_long.yaml
#
# benchmarks/pipeline_drive_long_125.yaml, _250.yaml and _500.yaml are this pipeline on
# the drive's first 125, 250 and 500 frames (docs/dynamic.md, "The long drive at scale").
workspace: workspace/drive_long
dataset: data_manifests/sample_drive_long_imported.yaml
# one style per sub-folder (sunset, winter, night)
styles: workspace/datasets/sample_drive_long/styles
# the augmented frames of a (sequence, style) render in this many tasks
view_chunks: 2

stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - name: reconstruct
    uses: import_scene
    partition: sequence
    inputs: {manifest: ingest.manifest}
  # sorted in space with the bounds of every 4,096 rows recorded: lift and
  # augment_frames read per view only what its camera can see
  - name: index
    uses: index_scene
    partition: sequence
    inputs: {store: reconstruct.store}
  - name: features
    uses: features
    partition: sequence
    inputs: {manifest: ingest.manifest}
    params: {encoder: {name: labels}}
  - name: autoencoder
    uses: autoencoder
    partition: sequence
    inputs: {features: features}
    # a bounded number of steps over all frames: a longer drive holds no more classes
    params: {epochs: 2, min_steps: 120, max_pixels_per_step: 2048, max_steps: 1000}
  - name: lift
    uses: lift
    partition: sequence
    inputs: {gaussians: index.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}
    params: {method: average}
  - name: scene_cache
    uses: style_scene_cache
    partition: sequence
    inputs: {store: lift.store, autoencoder: autoencoder}
  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {encoder: {name: labels}, clusters: 10}
  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {store: lift.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {iterations: 2, temperature: 100, content_stats: matched, zero_sh_rest: true}
  # no far plane (param far): this stand-in's sky is Gaussians 20 km out, which
  # any far cuts (docs/dynamic.md, "A far plane")
  - name: augment_frames
    uses: augment_frames
    partition: sequence_style_chunk
    inputs: {store: stylize.store, boxes: reconstruct, manifest: ingest.manifest}
    params: {cameras: ["00", "01"], sh_degree: 0}
  - name: augment
    uses: augment_dataset
    partition: style
    inputs: {frames: augment_frames.frames, manifest: ingest.manifest}

publish:
  outputs/drive_long_kitti360/{style}: augment.dataset

scheduler:
  workers: 0
  retries: 0
