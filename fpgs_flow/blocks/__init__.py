"""Large-scale scenes: block partitioning on the ground plane and the
seamless merge of per-block reconstructions."""

from .partition import Block, BlockLayout, GroundFrame, estimate_ground_frame, partition_scene

__all__ = ["Block", "BlockLayout", "GroundFrame", "estimate_ground_frame", "partition_scene"]
