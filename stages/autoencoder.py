"""Stage ``autoencoder``: the per-scene semantic autoencoder 384 -> 16 -> 384,
trained by streaming the stored feature maps; reports held-out cosine."""

from __future__ import annotations

from typing import Any

from pydantic import SerializationInfo, SerializerFunctionWrapHandler, model_serializer

from fpgs_flow.engine import StageContext, StageError, StageParams, stage
from fpgs_flow.params import config_from, int_field
from fpgs_flow.semantics.ae_config import AESchedule, AETrainConfig


class AutoencoderParams(StageParams, AESchedule):
    """The knobs of :class:`~fpgs_flow.semantics.ae_config.AESchedule` (one
    definition, flat in the pipeline) and the held-out frames."""

    #: Held-out frames: the "test" split when the store has it, else every k-th frame.
    holdout_every: int = int_field(8, ge=0, le=1_000_000)

    @model_serializer(mode="wrap")
    def _dump(self, handler: SerializerFunctionWrapHandler, info: SerializationInfo) -> dict[str, Any]:
        # max_steps left out of the dump (so of the key) while unset: the
        # autoencoders of pipelines that do not cap their steps keep their keys
        d = handler(self)
        if self.max_steps is None:
            d.pop("max_steps", None)
        return d

    def train_config(self) -> AETrainConfig:
        """The trainer's config: these values of its knobs, library defaults for the rest."""
        return config_from(self, AETrainConfig)


class _Frames:
    """Frames of one or several feature stores behind one index."""

    def __init__(self, stores) -> None:
        self.stores = stores
        self.index = [(s, i) for s in stores for i in range(len(s))]

    def read(self, k: int):
        s, i = self.index[k]
        return s.read(i)

    @property
    def class_ids_coded(self) -> bool:
        return all(s.class_ids_coded for s in self.stores)

    def read_ids(self, k: int):
        s, i = self.index[k]
        return s.read_ids(i)

    def split(self, k: int) -> str:
        s, i = self.index[k]
        return s.splits[i]


@stage("autoencoder", version="3", params=AutoencoderParams, inputs={"features": "features"},
       outputs={"autoencoder.pt": "autoencoder", "report.json": "json"}, partitioning=("none", "sequence"))
def autoencoder(ctx: StageContext[AutoencoderParams]) -> None:
    """Train the scene autoencoder on every stored frame map except the held-out ones."""
    import time

    from fpgs_flow.semantics.autoencoder import evaluate_autoencoder, save_autoencoder, train_autoencoder

    p = ctx.params
    loaded = ctx.load("features")  # one FeatureStore, or label -> FeatureStore over partitions
    stores = sorted(loaded.values(), key=lambda s: str(s.path)) if isinstance(loaded, dict) else [loaded]
    encoders = {s.encoder.get("encoder") for s in stores}
    if len(encoders) != 1:
        raise StageError(f"autoencoder: feature stores come from different encoders {sorted(map(str, encoders))}")
    frames = _Frames(stores)
    train, test = _split(frames, p.holdout_every)
    cfg = p.train_config()
    t0 = time.perf_counter()
    res = train_autoencoder(frames, train, cfg, progress=lambda f, m: ctx.progress(0.95 * f, m))
    train_s = time.perf_counter() - t0
    ev = evaluate_autoencoder(res.model, frames, test)
    encoder = stores[0].encoder
    save_autoencoder(res.model, ctx.output("autoencoder.pt"), extra={"encoder": encoder})
    report = {"encoder": encoder, "train_frames": len(train), "heldout_frames": len(test), "steps": res.steps,
              "epochs": res.epochs, "heldout": ev}
    # A class the autoencoder collapses onto another shows as a low 5th
    # percentile long before it moves the mean (the sky is ~5 % of a view).
    if ev["cosine_p05"] < 0.5:
        report["warning"] = (f"5% of held-out pixels reconstruct with cosine < {ev['cosine_p05']:.2f}: "
                             "a semantic class is probably lost; train longer (min_steps) or on more pixels")
    ctx.save("report.json", report, indent=2)
    ctx.progress(1.0, f"held-out cosine {ev['cosine_mean']:.4f} (5th percentile {ev['cosine_p05']:.4f})"
                 + (f"; WARNING: {report['warning']}" if "warning" in report else ""))
    ctx.record(encoder=encoder.get("encoder"), heldout_cosine=ev["cosine_mean"], heldout_cosine_p05=ev["cosine_p05"],
               steps=res.steps, train_seconds=round(train_s, 3),
               # a mean over the batch, summed in a thread-count dependent order (the weights are not):
               # a fact of this run, not of the key, so not in report.json
               final_loss=res.losses[-1])


def _split(frames: _Frames, holdout_every: int) -> tuple[list[int], list[int]]:
    """(train, held-out) frame indices: the test split, else every
    ``holdout_every``-th training frame."""
    n = len(frames.index)
    test = [k for k in range(n) if frames.split(k) == "test"]
    train = [k for k in range(n) if frames.split(k) == "train"]
    if not test:
        test = train[:: max(1, holdout_every)]
        train = [k for k in train if k not in set(test)]
    if not train or not test:
        raise StageError(f"autoencoder: need training and held-out frames, have {len(train)} train / {len(test)} held out")
    return train, test
