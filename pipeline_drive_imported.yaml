# pipeline_drive.yaml with the 4D scene imported instead of reconstructed:
# import_scene reads the dataset manifest's scene: block (a 4D scene .ply,
# docs/dynamic.md "4D scene format") and gives what reconstruct_4d gives, the
# store with its instance ids and boxes.json from the dataset's 3D boxes;
# lift, stylize, render_frames and the augmented dataset take it unchanged.
# Make the .ply first (data_manifests/sample_drive_imported.yaml says how), then
#
#   FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow batch-stylize pipeline_drive_imported.yaml
workspace: workspace/drive_imported
dataset: data_manifests/sample_drive_imported.yaml
# one style per sub-folder of the drive's styles/ (sunset, winter, night)
styles: workspace/datasets/sample_drive/styles
# the augmented frames of a (sequence, style) render in this many parallel tasks
view_chunks: 2

stages:
  - name: ingest
    uses: ingest
    partition: sequence

  - name: reconstruct
    uses: import_scene
    partition: sequence
    inputs: {manifest: ingest.manifest}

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
  outputs/drive_imported/{sequence}/{style}.mp4: frames.video.mp4
  outputs/drive_imported/{sequence}/{style}.ply: frames.scene.ply
  outputs/drive_imported_kitti360/{style}: augment.dataset

scheduler:
  workers: 0
  retries: 0
