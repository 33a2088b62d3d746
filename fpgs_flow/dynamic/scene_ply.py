"""The 4D scene format: a time-variant scene (static background plus moving
instances) as one INRIA 3DGS .ply and the dataset's 3D boxes.

The .ply is the standard binary little-endian INRIA layout
(:mod:`fpgs_flow.gaussians.ply`: ``x y z nx ny nz f_dc_* f_rest_* opacity
scale_* rot_*``, raw pre-activation values) with one more vertex property,
``property int instance_id``:

- ``-1``: a static Gaussian, in world coordinates of the dataset;
- ``k >= 0``: a Gaussian of instance ``k`` (the dataset's global instance id,
  KITTI-360's ``semanticId * 1000 + instanceId``), in the **unit cube of its
  box**: the box's object frame in which the box is ``[-0.5, 0.5]^3``, so
  ``obj_to_world(t)`` of the box (rotation times size, as KITTI-360's
  ``data_3d_bboxes`` store it) places it at frame t. Its ``scale_*`` are in
  those cube units too (a 1 cm splat on a 4 m long car is 0.0025 along the
  box's length axis); SH bands above DC are in the cube's frame.

This is exactly what the Gaussian store of ``reconstruct_4d`` holds (its
``instance_id`` field and box-local unit cubes, see :mod:`.scene`), so
:func:`export_scene_ply` and the ``import_scene`` stage round-trip a store
row for row. The tracks are not in the file: they are the dataset's 3D
boxes, read by ingest (``objects.parquet``) into :class:`.BoxTracks`; every
instance id of the .ply must have a track there (:func:`check_instances`).
"""

from __future__ import annotations

from pathlib import Path

from fpgs_flow.errors import UserInputError

from ..gaussians.store import GaussianStore
from .boxes import BoxTracks


def store_instance_ids(store: GaussianStore) -> list[int]:
    """The instance ids >= 0 of a store's ``instance_id`` field (ascending)."""
    import numpy as np

    if "instance_id" not in store.fields:
        return []
    seen: set[int] = set()
    for _, _, chunk in store.iter_chunks(["instance_id"]):
        seen.update(int(i) for i in np.unique(chunk["instance_id"]) if i >= 0)
    return sorted(seen)


def export_scene_ply(store: GaussianStore | str | Path, path: str | Path, normals: bool = True) -> int:
    """Write a 4D store (static + instance Gaussians) as the 4D scene .ply;
    returns the number of rows. A store without instance Gaussians is
    written too (every ``instance_id`` -1)."""
    from ..gaussians.ply import export_ply

    return export_ply(store, path, normals=normals, instance_ids=True)


def check_instances(ply_name: str, instance_ids: list[int], tracks: BoxTracks) -> None:
    """One-line error when instance ids of a 4D .ply have no track in the
    dataset's 3D boxes."""
    unknown = sorted(set(instance_ids) - set(tracks.tracks))
    if unknown:
        shown = ", ".join(str(i) for i in unknown[:10]) + (f" (+{len(unknown) - 10} more)" if len(unknown) > 10 else "")
        known = ", ".join(str(i) for i in tracks.instance_ids[:10]) or "none"
        raise UserInputError(f"{ply_name}: instance ids {shown} have no track in the dataset's 3D boxes of sequence "
                             f"{tracks.sequence} (its moving instances: {known}"
                             f"{' ...' if len(tracks.tracks) > 10 else ''})")
