"""Stage ``render_frames``: a 4D scene (original or stylised) rendered at a
run of frame indices of one camera into a PNG sequence and an mp4, plus a
.ply of static and dynamic Gaussians placed at one chosen frame.

With ``ply_frames: true`` it also writes ``frames_ply/frame_000000.ply``...:
the composed scene at every rendered frame, numbered 0, 1, 2... in render
order (the sequence splat editors import as an animation; the frame each
file shows is in ``frames/_info.json``).

Inputs: ``store`` (a Gaussian store with instance ids, e.g. ``reconstruct_4d``
or ``stylize``), ``boxes`` (the ``reconstruct_4d`` artifact or its
boxes.json), ``manifest`` (cameras). Partitioned per sequence, or per
(sequence, style) after a stylisation. A spatially indexed store
(``index_scene``) is never loaded whole: each frame reads what its camera
sees, and the .ply files are placed and written part by part.
"""

from __future__ import annotations

from typing import Any

from pydantic import SerializationInfo, SerializerFunctionWrapHandler, model_serializer

from fpgs_flow.engine import Output, StageContext, StageError, StageParams, stage
from fpgs_flow.gaussians.far import FarOptions
from fpgs_flow.params import RGB, bool_field, float_field, int_field, shared

from ._kinds import write_json


class RenderFramesParams(StageParams):
    #: "all", "START:END[:STEP]" (inclusive, STEP may be fractional) or "4,5.5,9"
    frames: str = "all"
    camera: str = "00"
    scale: float = float_field(1.0, gt=0, le=4)
    fps: float = float_field(10.0, gt=0, le=1000)
    video: bool = bool_field(True)
    #: frame of the objects in scene.ply; null = the middle rendered frame
    ply_frame: float | None = float_field(None, ge=0)
    sh_degree: int | None = int_field(None, ge=0, le=3)
    background: RGB = (0.0, 0.0, 0.0)
    depth: bool = bool_field(False)
    #: also one .ply per rendered frame in frames_ply/ (a numbered sequence)
    ply_frames: bool = bool_field(False)
    #: far plane of the frames in metres (null: none); the .ply files are whole
    far: float | None = shared(FarOptions, "far")

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler, info: SerializationInfo) -> dict[str, Any]:
        # Left out of the dump (so of the key) while off: the artifacts of
        # pipelines that do not ask for .ply frames (or a far plane) keep their keys.
        d = handler(self)
        if not self.ply_frames:
            d.pop("ply_frames", None)
        if self.far is None:
            d.pop("far", None)
        return d


# version 2: no empty video.mp4 when video is off (an optional output)
@stage("render_frames", version="3", params=RenderFramesParams,
       inputs={"store": "gaussians", "boxes": "boxes", "manifest": "manifest"},
       outputs={"frames": "frames", "video.mp4": Output("video", optional=True), "scene.ply": "ply",
                "frames_ply": "frames"},
       partitioning=("sequence", "sequence_style", "none"))
def render_frames(ctx: StageContext[RenderFramesParams]) -> None:
    """Render a 4D scene at frame indices to PNGs + mp4, and a .ply at one frame."""
    from fpgs_flow.dynamic.boxes import parse_frame_selection
    from fpgs_flow.dynamic.render import render_sequence, write_video
    from fpgs_flow.dynamic.ply_frames import write_ply_sequence, write_scene_ply
    from fpgs_flow.gaussians.tensors import GaussianTensors

    p = ctx.params
    store = ctx.load_one("store")
    tracks = ctx.load_one("boxes")
    m = ctx.load_one("manifest")
    mpath = m.path
    seq = ctx.partition.get("sequence") or tracks.sequence
    rows = [r for r in m.frame_rows() if seq is None or r["sequence"] == seq]
    cam_rows = [r for r in rows if str(r["camera"]) == p.camera]
    if not cam_rows:
        raise StageError(f"{mpath}: no frames of camera {p.camera!r} in sequence {seq}")
    frames = parse_frame_selection(p.frames, [int(r["frame_index"]) for r in cam_rows])
    # a spatially indexed store (index_scene) is read frame by frame, what each camera sees
    g = store if store.row_bounds is not None else GaussianTensors.from_store(store)
    ctx.progress(0.0, f"rendering {len(frames)} frames")
    pngs = render_sequence(g, tracks, rows, frames, ctx.output("frames"), camera=p.camera, scale=p.scale,
                           depth=p.depth, sh_degree=p.sh_degree, background=p.background, far=p.far,
                           progress=lambda f, msg: ctx.progress((0.45 if p.ply_frames else 0.9) * f, msg))
    if p.video:  # an optional output: absent when disabled
        write_video(pngs, ctx.output("video.mp4"), p.fps)
    ply_frame = p.ply_frame if p.ply_frame is not None else frames[len(frames) // 2]
    ply_gaussians = write_scene_ply(g, tracks, float(ply_frame), ctx.output("scene.ply"))  # placed part by part
    plys = write_ply_sequence(g, tracks, frames if p.ply_frames else [], ctx.output("frames_ply"),
                              progress=lambda f, msg: ctx.progress(0.45 + 0.45 * f, msg))
    write_json(ctx.output("frames") / "_info.json",
               {"sequence": seq, "camera": p.camera, "frames": frames, "ply_frame": ply_frame,
                "store": ctx.paths.record(store.path, ctx.output("frames")),  # no machine path in the bytes
                "partition": dict(ctx.partition),
                **({"ply_frames": {pl.name: f for pl, f in zip(plys, frames)}} if plys else {})})
    ctx.record(frames=len(frames), ply_frame=ply_frame, n_gaussians=store.n, ply_gaussians=ply_gaussians,
               **({"ply_frames": len(plys)} if p.ply_frames else {}), **({"far": p.far} if p.far is not None else {}))
