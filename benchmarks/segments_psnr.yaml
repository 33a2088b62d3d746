# Segments versus one reconstruction of the whole drive (docs/dynamic.md,
# Segments): the small sample drive reconstructed once whole and once in 3
# segments of at most 18 m sharing 4 m, merged; both with the same short CPU
# schedule (300 iterations at half resolution, each segment as many as the
# whole). Run with `python benchmarks/bench_segments.py`.
workspace: ../workspace/bench_segments
dataset: ../data_manifests/sample_drive.yaml
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - name: whole
    uses: reconstruct_4d
    partition: sequence
    inputs: {manifest: ingest.manifest}
    params: &recon {iterations: 300, sh_degree: 0, resolution_scale: 0.5, max_init_points: 20000, densify_from: 100, densify_until: 250,
             densify_every: 50, opacity_reset_every: 100000, checkpoint_every: 0, random_points_per_box: 2000}
  - {name: segments, uses: segment_drive, partition: sequence, inputs: {manifest: ingest.manifest},
     params: {length_m: 18, overlap_m: 4}}
  - name: recon
    uses: reconstruct_4d
    partition: sequence_segment
    inputs: {manifest: ingest.manifest, segments: segments}
    params: *recon
  - name: merged
    uses: merge_segments
    partition: sequence
    inputs: {segments: segments, stores: recon.store, boxes: recon, manifest: ingest.manifest}
    params: {resolution_scale: 0.5}
scheduler: {workers: 0, retries: 0}
