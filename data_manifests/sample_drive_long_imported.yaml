# The long drive (data_manifests/sample_drive_long.yaml: 1,000 posed frames x
# cameras 00/01 at 704x188) with its surfel stand-in as the 4D scene to import
# (docs/dynamic.md, "A stand-in for a GPU-trained drive"), made once with
#   fpgs-flow synth drive --size long --seed 0 --out workspace/datasets/sample_drive_long
#   fpgs-flow synth surfels --dataset workspace/datasets/sample_drive_long --frames 4:1003 --max-views 125 --out workspace/standins/sample_drive_long_4d.ply
# (static discs from one training view in 8 frames, spread along the drive).
# benchmarks/drive_long_125.yaml, _250.yaml and _500.yaml are the same drive
# cut to its first 125, 250 and 500 frames, each with the stand-in of those frames.
name: sample_drive_long
description: The long synthetic drive with a 4D scene .ply to import.
reader: kitti360
root: ../workspace/datasets/sample_drive_long
sequences: ["2013_05_28_drive_0000_sync"]
frames: "4:1003"
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: long, seed: 0}
scene: {ply: ../workspace/standins/sample_drive_long_4d.ply}
