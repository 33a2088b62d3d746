# data_manifests/sample_drive_long_imported.yaml cut to the drive's first 125
# frames (4:128), with the stand-in of those frames only, made with
#   fpgs-flow synth surfels --dataset workspace/datasets/sample_drive_long --frames 4:128 --max-views 16 --out workspace/standins/sample_drive_long_125_4d.ply
# (as the whole drive's: one static view in 8 frames). pipeline_drive_long_125.yaml runs it.
name: sample_drive_long
description: The first 125 frames of the long synthetic drive with a 4D scene .ply to import.
reader: kitti360
root: ../workspace/datasets/sample_drive_long
sequences: ["2013_05_28_drive_0000_sync"]
frames: "4:128"
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: long, seed: 0}
scene: {ply: ../workspace/standins/sample_drive_long_125_4d.ply}
