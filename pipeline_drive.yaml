# The 4D pipeline: the synthetic drive (KITTI-360 layout, generated on first
# use from data_manifests/sample_drive.yaml), reconstructed per sequence as
# time-variant Gaussians (static background + one Gaussian set per moving
# car, placed by its per-frame 3D box), restyled per (sequence, style), and
# rendered as a PNG sequence + mp4 with a .ply of the scene at one frame.
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow batch-stylize pipeline_drive.yaml
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow batch-stylize pipeline_drive.yaml --styles MY_STYLES/
#
# Adding a style runs only that style's dictionary / stylize / render_frames
# tasks; a failed (sequence, style) task is redone alone by `fpgs-flow resume`.
# Stylisation here uses the global style code (semantic: false): the lift
# stage is not partitioned per sequence yet (see docs/dynamic.md).
workspace: workspace/drive
dataset: data_manifests/sample_drive.yaml
# one style per sub-folder of the drive's styles/ (sunset, winter, night)
styles: workspace/datasets/sample_drive/styles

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

  - name: dictionary
    uses: style_dictionary
    partition: style
    params: {semantic: false}

  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {store: reconstruct.store, dictionary: dictionary}
    params: {semantic: false, zero_sh_rest: true}

  - name: frames
    uses: render_frames
    partition: sequence_style
    inputs: {store: stylize.store, boxes: reconstruct, manifest: ingest.manifest}
    params: {frames: all, camera: "00", fps: 10, sh_degree: 0}

publish:
  outputs/drive/{sequence}/{style}.mp4: frames.video.mp4
  outputs/drive/{sequence}/{style}.ply: frames.scene.ply

scheduler:
  workers: 0
  retries: 0
