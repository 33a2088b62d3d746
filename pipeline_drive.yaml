# The 4D pipeline: the synthetic drive (KITTI-360 layout, generated on first
# use from data_manifests/sample_drive.yaml), reconstructed per sequence as
# time-variant Gaussians (static background + one Gaussian set per moving
# car, placed by its per-frame 3D box), restyled per (sequence, style), and
# rendered as a PNG sequence + mp4 with a .ply of the scene at one frame,
# and written out per style as an augmented KITTI-360 dataset (every posed
# frame of cameras 00 and 01, the source's labels, poses and calibration).
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow batch-stylize pipeline_drive.yaml
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow batch-stylize pipeline_drive.yaml --styles MY_STYLES/
#
# Adding a style runs only that style's tasks (dictionary, stylize, frames,
# augment_frames, its tree); adding a sequence runs only that sequence's, and
# re-links each style's tree (docs/dynamic.md, Batches). A failed (sequence,
# style) task is redone alone by `fpgs-flow resume`.
# The semantic field is lifted per sequence onto static and moving Gaussians
# alike (each view rendered with its frame's boxes), so the stylisation
# matches parts as in pipeline.yaml; colours do not depend on time.
workspace: workspace/drive
dataset: data_manifests/sample_drive.yaml
# one style per sub-folder of the drive's styles/ (sunset, winter, night)
styles: workspace/datasets/sample_drive/styles
# the augmented frames of a (sequence, style) render in this many parallel tasks
view_chunks: 2

stages:
  - name: ingest
    uses: ingest
    partition: sequence

  - name: reconstruct
    uses: reconstruct_4d
    partition: sequence
    inputs: {manifest: ingest.manifest}
    params: {iterations: 1500, sh_degree: 1, sh_increase_every: 500, densify_from: 200, densify_until: 1000,
             densify_every: 100, opacity_reset_every: 100000}

  # semantic field per sequence: label-map features (set encoder.name:
  # dino_vits8 with its weights for DINO), the scene's autoencoder, lifting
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
    inputs: {gaussians: reconstruct.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}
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
    inputs: {store: stylize.store, boxes: reconstruct, manifest: ingest.manifest}
    params: {frames: all, camera: "00", fps: 10, sh_degree: 0}

  # augmented dataset: every posed frame of both cameras at the source
  # resolution, in view_chunks parallel parts, assembled per style into one
  # KITTI-360 tree of all sequences (docs/dynamic.md, Augmented datasets)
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
  outputs/drive/{sequence}/{style}.mp4: frames.video.mp4
  outputs/drive/{sequence}/{style}.ply: frames.scene.ply
  outputs/drive_kitti360/{style}: augment.dataset

scheduler:
  workers: 0
  retries: 0
