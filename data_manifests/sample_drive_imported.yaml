# The sample drive with a 4D scene trained elsewhere (docs/dynamic.md, 4D scene
# format): here the drive's surfel stand-in, made once with
#   fpgs-flow synth drive --size small --seed 0 --out workspace/datasets/sample_drive
#   fpgs-flow synth surfels --dataset workspace/datasets/sample_drive --max-views 16 --out workspace/datasets/sample_drive_4d.ply
# A drive trained with VEGS or Street Gaussians goes in the same place once
# written in the 4D scene format (instance_id per Gaussian, instances in
# their box's unit cube).
name: sample_drive
description: Synthetic street drive (as sample_drive.yaml) with a 4D scene .ply to import.
reader: kitti360
root: ../workspace/datasets/sample_drive
sequences: ["2013_05_28_drive_0000_sync"]
frames: "4:43"
cameras: ["00", "01"]
test_every: 8
synthetic: {kind: drive, size: small, seed: 0}
scene: {ply: ../workspace/datasets/sample_drive_4d.ply}
