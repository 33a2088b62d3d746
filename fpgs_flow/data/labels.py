"""KITTI-360 semantic label table (the devkit's ``labels.py`` facts).

Manifests, label maps and 3D boxes use the label ``id`` (car = 26). The
``data_3d_bboxes`` XML files store the *kittiId* in their ``semanticId``
field (car = 13); :func:`kitti_id_to_label_id` maps it back.
"""

from __future__ import annotations

from typing import NamedTuple

from fpgs_flow.errors import UserInputError


class Label(NamedTuple):
    name: str
    id: int
    kitti_id: int
    category: str


LABELS: tuple[Label, ...] = (
    Label("unlabeled", 0, -1, "void"),
    Label("ego vehicle", 1, -1, "void"),
    Label("rectification border", 2, -1, "void"),
    Label("out of roi", 3, -1, "void"),
    Label("static", 4, -1, "void"),
    Label("dynamic", 5, -1, "void"),
    Label("ground", 6, -1, "void"),
    Label("road", 7, 1, "flat"),
    Label("sidewalk", 8, 3, "flat"),
    Label("parking", 9, 2, "flat"),
    Label("rail track", 10, 10, "flat"),
    Label("building", 11, 11, "construction"),
    Label("wall", 12, 7, "construction"),
    Label("fence", 13, 8, "construction"),
    Label("guard rail", 14, 30, "construction"),
    Label("bridge", 15, 31, "construction"),
    Label("tunnel", 16, 32, "construction"),
    Label("pole", 17, 21, "object"),
    Label("polegroup", 18, -1, "object"),
    Label("traffic light", 19, 23, "object"),
    Label("traffic sign", 20, 24, "object"),
    Label("vegetation", 21, 5, "nature"),
    Label("terrain", 22, 4, "nature"),
    Label("sky", 23, 9, "sky"),
    Label("person", 24, 19, "human"),
    Label("rider", 25, 20, "human"),
    Label("car", 26, 13, "vehicle"),
    Label("truck", 27, 14, "vehicle"),
    Label("bus", 28, 34, "vehicle"),
    Label("caravan", 29, 16, "vehicle"),
    Label("trailer", 30, 15, "vehicle"),
    Label("train", 31, 33, "vehicle"),
    Label("motorcycle", 32, 17, "vehicle"),
    Label("bicycle", 33, 18, "vehicle"),
    Label("garage", 34, 12, "construction"),
    Label("gate", 35, 6, "construction"),
    Label("stop", 36, 29, "construction"),
    Label("smallpole", 37, 22, "object"),
    Label("lamp", 38, 25, "object"),
    Label("trash bin", 39, 26, "object"),
    Label("vending machine", 40, 27, "object"),
    Label("box", 41, 28, "object"),
    Label("unknown construction", 42, 35, "void"),
    Label("unknown vehicle", 43, 36, "void"),
    Label("unknown object", 44, 37, "void"),
)

BY_NAME: dict[str, Label] = {lab.name: lab for lab in LABELS}
BY_ID: dict[int, Label] = {lab.id: lab for lab in LABELS}
BY_KITTI_ID: dict[int, Label] = {lab.kitti_id: lab for lab in LABELS if lab.kitti_id >= 0}

# Label ids the synthetic worlds use.
ROAD, SIDEWALK, BUILDING, POLE, VEGETATION, TERRAIN, SKY, CAR = 7, 8, 11, 17, 21, 22, 23, 26
#: VEGS treats these label ids as dynamic object classes.
DYNAMIC_CLASS_IDS: frozenset[int] = frozenset({26, 27, 28, 29, 30})


def kitti_id_to_label_id(kitti_id: int) -> int:
    """Map a ``semanticId`` of the 3D-box XML (a kittiId) to the label id."""
    try:
        return BY_KITTI_ID[int(kitti_id)].id
    except KeyError:
        raise UserInputError(f"unknown KITTI-360 kittiId {kitti_id}") from None
