# Embedded 4D demo: the synthetic stereo drive in the KITTI-360 layout, small size.
# Create it once with:
#   fpgs-flow synth drive --size small --seed 0 --out workspace/datasets/sample_drive
name: sample_drive
description: Synthetic street drive, 40 posed frames x cameras 00/01 at 352x94, two moving cars with per-frame 3D boxes.
reader: kitti360
root: ../workspace/datasets/sample_drive
sequences: ["2013_05_28_drive_0000_sync"]
frames: "4:43"
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: small, seed: 0}
