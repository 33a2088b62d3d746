"""Stage ``segment_drive``: split each sequence's trajectory into
overlapping segments (``fpgs_flow.dynamic.segments``) and publish them as
the ``segment`` partition, which ``reconstruct_4d`` and ``merge_segments``
are then partitioned by."""

from __future__ import annotations

from pydantic import model_validator

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import float_field, int_field


#: windows of a few hundred metres keep a CPU reconstruction of a segment
#: within memory; the overlap gives the merge shared views at each boundary
DEFAULT_LENGTH_M, DEFAULT_OVERLAP_M = 200.0, 30.0


class SegmentParams(StageParams):
    """A window length and its overlap, both in metres along the driven
    trajectory or both in frames: ``{length_m: 200, overlap_m: 30}`` or
    ``{length_frames: 300, overlap_frames: 40}``; neither set: 200 m
    windows sharing 30 m."""

    length_m: float | None = float_field(None, gt=0)
    overlap_m: float | None = float_field(None, ge=0)
    length_frames: int | None = int_field(None, ge=1)
    overlap_frames: int | None = int_field(None, ge=0)

    @model_validator(mode="after")
    def _one_unit(self) -> SegmentParams:
        metres = self.length_m is not None or self.overlap_m is not None
        frames = self.length_frames is not None or self.overlap_frames is not None
        if metres and frames:
            raise ValueError("set length_m (with overlap_m) or length_frames (with overlap_frames), not both")
        if not metres and not frames:
            return self  # the default windows (unit())
        length, overlap = (self.length_m, self.overlap_m) if metres else (self.length_frames, self.overlap_frames)
        if length is None:
            raise ValueError(f"overlap_{'m' if metres else 'frames'} needs length_{'m' if metres else 'frames'}")
        if overlap is not None and overlap >= length:
            raise ValueError(f"the overlap ({overlap}) must be shorter than the length ({length})")
        return self

    def unit(self) -> tuple[str, float, float]:
        """(unit, length, overlap) with the unit ``m`` or ``frames``."""
        if self.length_m is None and self.length_frames is None:
            return "m", DEFAULT_LENGTH_M, DEFAULT_OVERLAP_M
        if self.length_m is not None:
            return "m", float(self.length_m), float(self.overlap_m or 0.0)
        return "frames", float(self.length_frames or 0), float(self.overlap_frames or 0)


@stage("segment_drive", version="1", params=SegmentParams, inputs={"manifest": "manifest"},
       outputs={"segments.json": "segments"}, partitioning="sequence", publishes=["segment"])
def segment_drive(ctx: StageContext[SegmentParams]) -> None:
    """Overlapping windows along the sequence's posed frames."""
    from fpgs_flow.dynamic.segments import FrameCameras, SegmentLayout
    from fpgs_flow.errors import UserInputError

    seq = ctx.partition["sequence"]
    m = ctx.load("manifest")
    rows = [r for r in m.frame_rows() if r["sequence"] == seq]
    unit, length, overlap = ctx.params.unit()
    try:
        layout = SegmentLayout.build(FrameCameras.from_rows(rows), unit=unit, length=length, overlap=overlap,
                                     sequence=seq)
    except UserInputError as exc:
        raise StageError(f"segment_drive: sequence {seq} of {m.path}: {exc}") from exc
    layout.save(ctx.output("segments.json"))
    ctx.publish_partitions("segment", layout.ids)
    owner = layout.frame_owner
    ctx.record(unit=unit, total=float(layout.coord[-1]) if unit == "m" else len(layout.frames),
               segments={sid: {"frames": int(layout.window_mask(k).sum()), "owned": int((owner == k).sum())}
                         for k, sid in enumerate(layout.ids)})
    ctx.log.info("segment_drive: %s: %d segments", seq, layout.count)
