"""Synthetic datasets in real on-disk formats: a procedural town as a COLMAP
dataset (:mod:`.city`) and a 4D stereo drive in the KITTI-360 layout
(:mod:`.drive`), rendered by a small ray caster (:mod:`.raycast`)."""
