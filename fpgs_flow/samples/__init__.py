"""Synthetic datasets in real on-disk formats: a procedural town as a COLMAP
dataset (:mod:`.city`) and a 4D stereo drive in the KITTI-360 layout
(:mod:`.drive`): worlds described in :mod:`.world`, rendered by a small ray
caster (:mod:`.raycast`) and :mod:`.shading`."""
