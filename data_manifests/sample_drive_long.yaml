# The long synthetic drive: a KITTI-360-layout sequence over a curved route
# (1,000 posed frames, 1.18 km driven, three 90-degree turns), both cameras.
# Create it once with (see docs/datasets.md for its time and memory):
#   fpgs-flow synth drive --size long --seed 0 --out workspace/datasets/sample_drive_long
name: sample_drive_long
description: Synthetic drive over a curved route, 1,000 posed frames x cameras 00/01 at 704x188, 34 moving cars (ahead, overtaking, oncoming) with per-frame 3D boxes, 98 parked cars.
reader: kitti360
root: ../workspace/datasets/sample_drive_long
sequences: ["2013_05_28_drive_0000_sync"]
frames: "4:1003"
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: long, seed: 0}
