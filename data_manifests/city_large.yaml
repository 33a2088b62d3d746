# City scale (issue 19): the large synthetic town, and a surfel stand-in for
# a GPU-trained scene of it, imported by pipeline_city_large.yaml.
# `fpgs-flow run pipeline_city_large.yaml` generates both on first use (the
# town takes 3-8 min on 2 cores; the 3M surfels 2-3 min to place, then about
# 6.5 min an epoch to fit to the training views, 20 epochs: 18 at four times
# 3DGS's learning rates, the last 2 at its rates, the rates chosen on held-out
# training views: docs/benchmarks.md); by hand:
#   fpgs-flow synth city --size large --seed 0 --out workspace/datasets/city_large
#   fpgs-flow synth surfels --dataset workspace/datasets/city_large --gaussians 3000000 \
#       --fit-epochs 20 --fit-lr-scale 4 --fit-anneal-epochs 2 --fit-anneal-lr-scale 1 \
#       --out workspace/datasets/city_large_surfels.ply [--psnr]
name: city_large
description: Synthetic procedural town, 248 m, 624 views at 384x288 (every 8th is a test view), label maps, depth; a 3M-surfel scene.
reader: colmap
root: ../workspace/datasets/city_large
sequences: ["0"]
test_every: 8
references:
  sunset: styles/sunset/images/*.png
  winter: styles/winter/images/*.png
  night: styles/night/images/*.png
synthetic: {kind: city, size: large, seed: 0, surfels: 3000000, surfel_fit_epochs: 20, surfel_fit_lr_scale: 4,
           surfel_fit_anneal_epochs: 2, surfel_fit_anneal_lr_scale: 1}
scene:
  ply: ../workspace/datasets/city_large_surfels.ply
  format: inria
