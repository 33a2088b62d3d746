# Embedded demo: the synthetic town (COLMAP layout), small size.
# Create it once with:
#   fpgs-flow synth city --size small --seed 0 --out workspace/datasets/sample_city
name: sample_city
description: Synthetic procedural town, 64 views at 192x144 (every 8th is a test view), KITTI-360 label maps, depth.
reader: colmap
root: ../workspace/datasets/sample_city
sequences: ["0"]
test_every: 8
references:
  sunset: styles/sunset/images/*.png
  winter: styles/winter/images/*.png
  night: styles/night/images/*.png
synthetic: {kind: city, size: small, seed: 0}
