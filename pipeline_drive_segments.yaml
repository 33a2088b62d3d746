# The sample drive in segments along its trajectory (docs/dynamic.md,
# Segments): each segment is reconstructed on its own frames, the segments
# are merged into one drive store (every static Gaussian and every car once,
# by ownership along the trajectory), the store is spatially indexed, and
# the drive is then lifted, stylised and rendered as in pipeline_drive.yaml.
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow run pipeline_drive_segments.yaml
#
# The small drive runs about 39 m: windows of at most 18 m sharing 4 m make
# 3 segments. A real KITTI-360 sequence takes e.g. {length_m: 200, overlap_m: 30}
# or {length_frames: 300, overlap_frames: 40}.
workspace: workspace/drive_segments
dataset: data_manifests/sample_drive.yaml
styles: workspace/datasets/sample_drive/styles

stages:
  - name: ingest
    uses: ingest
    partition: sequence

  - name: segments
    uses: segment_drive
    partition: sequence
    inputs: {manifest: ingest.manifest}
    params: {length_m: 18, overlap_m: 4}

  # one task per (sequence, segment): only the frames of its window
  - name: reconstruct
    uses: reconstruct_4d
    partition: sequence_segment
    inputs: {manifest: ingest.manifest, segments: segments}
    params: {iterations: 1500, sh_degree: 1, sh_increase_every: 500, densify_from: 200, densify_until: 1000,
             densify_every: 100, opacity_reset_every: 100000}

  # one drive store per sequence, evaluated on all its held-out frames
  # (metrics.json: PSNR near segment boundaries and away from them)
  - name: merge
    uses: merge_segments
    partition: sequence
    inputs: {segments: segments, stores: reconstruct.store, boxes: reconstruct, manifest: ingest.manifest}

  - name: index
    uses: index_scene
    partition: sequence
    inputs: {store: merge.store}

  - name: features
    uses: features
    partition: sequence
    inputs: {manifest: ingest.manifest}
    params: {encoder: {name: labels}}

  - name: autoencoder
    uses: autoencoder
    partition: sequence
    inputs: {features: features}
    params: {epochs: 2, min_steps: 120, max_pixels_per_step: 2048}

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

  - name: frames
    uses: render_frames
    partition: sequence_style
    inputs: {store: stylize.store, boxes: merge, manifest: ingest.manifest}
    params: {frames: all, camera: "00", fps: 10, sh_degree: 0}

publish:
  outputs/drive_segments/{sequence}/{style}.mp4: frames.video.mp4

scheduler:
  workers: 0
  retries: 0
