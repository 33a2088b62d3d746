# The tiny long drive (40 posed frames x cameras 00/01 at 176x48, two turns,
# six moving cars) for the seam benchmark (benchmarks/seams_style.yaml).
# The pipeline makes it on first use (its synth stage) under the git-ignored
# workspace/.
name: seams_drive
description: Synthetic curved drive, size long_tiny, for the stylisation seams across segments.
reader: kitti360
root: ../workspace/seams_data/drive_long_tiny
sequences: ["2013_05_28_drive_0000_sync"]
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: long_tiny, seed: 0}
