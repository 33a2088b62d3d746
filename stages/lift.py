"""Stage ``lift``: a 16-d semantic latent on every Gaussian (``average``:
training-free render-weighted average; ``distill``: L1 optimisation through
the rasterizer), written to a new store; plus debug pictures."""

from __future__ import annotations

from fpgs_flow.engine import Input, StageContext, StageError, StageParams, stage
from fpgs_flow.semantics.scene_lift import LiftOptions

from ._kinds import context_dataset_root


class LiftParams(StageParams, LiftOptions):
    """The lift's knobs (:class:`~fpgs_flow.semantics.scene_lift.LiftOptions`), flat in the pipeline."""


# version 2: the unused debug_frame knob is gone (the params' dump, so the key, changed)
@stage("lift", version="2", params=LiftParams,
       inputs={"gaussians": "gaussians", "manifest": "manifest", "features": "features", "autoencoder": "autoencoder",
               "sums": Input("lift_sums", required=False)},
       outputs={"store": "gaussians", "report.json": "json", "debug": "figures"}, partitioning=("none", "block", "sequence"))
def lift(ctx: StageContext[LiftParams]) -> None:
    """Encode each training view's features with the scene autoencoder, lift them onto the Gaussians
    (with ``sums``: reduce this block's rows from the view parts of ``lift_views`` instead)."""
    from fpgs_flow.semantics.scene_lift import LiftInputs, lift_scene

    for name in ("gaussians", "features", "autoencoder"):
        if isinstance(ctx.inputs[name], dict):
            raise StageError(f"lift: input {name!r} has several partitions; run lift per partition")
    ae = ctx.load_one("autoencoder")
    sums = ctx.load("sums")
    inputs = LiftInputs(store=ctx.load_one("gaussians"), features=ctx.load_one("features"), model=ae.model(),
                        manifest=ctx.path("manifest"),  # the library's readers take the folder
                        ae_encoder=(ae.extra().get("encoder") or {}).get("encoder"),
                        dataset_root=context_dataset_root(ctx), block=ctx.partition.get("block"),
                        sums=None if sums is None else [sums[k] for k in sorted(sums)] if isinstance(sums, dict) else [sums])
    done = lift_scene(inputs, ctx.output("store"), ctx.output("debug"), ctx.out_dir, ctx.params, progress=ctx.progress)
    ctx.save("report.json", done.report, indent=2)
    ctx.record(method=ctx.params.method, encoder=inputs.features.encoder.get("encoder"), gaussians=done.gaussians,
               lift_seconds=round(done.lift_seconds, 3), streamed=done.streamed)
