# One stylisation for the whole drive (issue 34 item 4): the tiny long drive
# cut into segments along its trajectory, each reconstructed alone, merged
# into one drive store, then lifted and stylised once per sequence and style
# exactly as pipeline_drive_segments.yaml does. benchmarks/bench_seams.py
# runs it and measures the warp error of consecutive frames that straddle a
# segment boundary against those inside one (docs/dynamic.md, Seams).
#
#   FPGS_FLOW_WEIGHTS=../shared/weights python benchmarks/bench_seams.py
workspace: ../workspace/bench_seams
dataset: seams_drive.yaml
styles: ../workspace/seams_data/drive_long_tiny/styles
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - {name: segments, uses: segment_drive, partition: sequence, inputs: {manifest: ingest.manifest},
     params: {length_m: 12, overlap_m: 3}}
  - name: recon
    uses: reconstruct_4d
    partition: sequence_segment
    inputs: {manifest: ingest.manifest, segments: segments}
    params: {iterations: 400, sh_degree: 1, sh_increase_every: 150, densify_from: 100, densify_until: 300,
             densify_every: 50, opacity_reset_every: 100000, checkpoint_every: 0}
  - name: merged
    uses: merge_segments
    partition: sequence
    inputs: {segments: segments, stores: recon.store, boxes: recon, manifest: ingest.manifest}
  - {name: index, uses: index_scene, partition: sequence, inputs: {store: merged.store}}
  # the semantic field, once per sequence (all its frames, every segment's Gaussians)
  - {name: features, uses: features, partition: sequence, inputs: {manifest: ingest.manifest},
     params: {encoder: {name: labels}}}
  - {name: autoencoder, uses: autoencoder, partition: sequence, inputs: {features: features},
     params: {epochs: 2, min_steps: 120, max_pixels_per_step: 2048}}
  - name: lift
    uses: lift
    partition: sequence
    inputs: {gaussians: index.store, manifest: ingest.manifest, features: features, autoencoder: autoencoder}
    params: {method: average}
  - {name: scene_cache, uses: style_scene_cache, partition: sequence, inputs: {store: lift.store, autoencoder: autoencoder}}
  - {name: dictionary, uses: style_dictionary, partition: style, params: {encoder: {name: labels}, clusters: 10}}
  # one stylisation of the merged drive store per style
  - name: stylize
    uses: stylize
    partition: sequence_style
    inputs: {store: lift.store, dictionary: dictionary, scene_cache: scene_cache}
    params: {iterations: 2, temperature: 100, content_stats: matched, zero_sh_rest: true}
scheduler: {workers: 0, retries: 0}
