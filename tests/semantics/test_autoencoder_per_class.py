"""The autoencoder's class-id steps (issue 34): a class-id store trains on
each distinct class of a step's pixels once, weighted by its count; the
per-pixel path stays bit-identical to the straightforward loop it was."""

from __future__ import annotations

import numpy as np
import torch

from fpgs_flow.semantics.autoencoder import (
    AETrainConfig,
    SemanticAutoencoder,
    autoencoder_loss,
    evaluate_autoencoder,
    sample_pixels,
    train_autoencoder,
    weighted_autoencoder_loss,
)
from fpgs_flow.semantics.labels import class_embedding_table

CLASSES = np.array([7, 8, 11, 17, 21, 23, 26], np.uint8)


class IdSource:
    """Class-id maps made on demand (a FeatureStore of the labels encoder's maps)."""

    class_ids_coded = True

    def __init__(self, h: int = 12, w: int = 20) -> None:
        self.h, self.w = h, w

    def read_ids(self, i: int) -> np.ndarray:
        cols = (np.arange(self.w) * len(CLASSES)) // self.w
        ids = CLASSES[np.roll(cols, 2 * i)]
        ids = np.broadcast_to(ids, (self.h, self.w)).copy()
        ids[: 1 + i % 3] = 23  # a "sky" band of varying height
        return ids

    def read(self, i: int) -> np.ndarray:
        return class_embedding_table()[self.read_ids(i)]


class DenseSource(IdSource):
    """The same maps, read as features only."""

    class_ids_coded = False


def reference_train(source, frames: list[int], cfg: AETrainConfig) -> tuple[SemanticAutoencoder, list[float]]:
    """The trainer before issue 34, written out plainly (no step cap): each
    step draws from its frames' full feature maps, cuts the pooled pixels to
    max_pixels_per_step with the torch generator, and runs every pixel."""
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = SemanticAutoencoder(in_dim=384, latent_dim=cfg.latent_dim)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    steps_per_epoch = -(-len(frames) // cfg.frames_per_step)
    losses = []
    for _ in range(max(cfg.epochs, -(-cfg.min_steps // steps_per_epoch))):
        order = rng.permutation(len(frames))
        for s in range(0, len(order), cfg.frames_per_step):
            x = torch.from_numpy(np.concatenate([sample_pixels(source.read(frames[int(j)]), cfg.pixels_per_frame, rng)
                                                 for j in order[s : s + cfg.frames_per_step]]))
            if x.shape[0] > cfg.max_pixels_per_step:
                x = x[torch.randperm(x.shape[0], generator=gen)[: cfg.max_pixels_per_step]]
            loss = autoencoder_loss(model(x), x, cfg.cos_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
    return model.eval(), losses


def _equal_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


CFG = AETrainConfig(epochs=1, min_steps=6, frames_per_step=3, pixels_per_frame=90, max_pixels_per_step=200, seed=4)


def test_the_per_pixel_paths_are_bit_identical_to_the_plain_loop():
    """Dense stores, and class-id stores with per_class=False: the same
    draws, the same pixels in the same order, so the same weights."""
    ref, ref_losses = reference_train(DenseSource(), list(range(6)), CFG)
    for source in (DenseSource(), IdSource()):
        res = train_autoencoder(source, list(range(6)), CFG, per_class=False)
        assert res.steps == 6 and res.losses == ref_losses
        assert _equal_weights(res.model, ref)


def test_the_weighted_loss_of_distinct_rows_is_the_per_pixel_loss():
    rng = np.random.default_rng(1)
    ids = rng.choice(CLASSES, size=500)
    torch.manual_seed(0)
    model = SemanticAutoencoder()
    x = torch.from_numpy(class_embedding_table()[ids])
    per_pixel = autoencoder_loss(model(x), x, 0.7)
    grads = torch.autograd.grad(per_pixel, list(model.parameters()))
    u, counts = np.unique(ids, return_counts=True)
    xu = torch.from_numpy(class_embedding_table()[u])
    weighted = weighted_autoencoder_loss(model(xu), xu, torch.from_numpy(counts), 0.7)
    torch.testing.assert_close(weighted, per_pixel, rtol=1e-6, atol=0)
    for g, gw in zip(grads, torch.autograd.grad(weighted, list(model.parameters()))):
        torch.testing.assert_close(gw, g, rtol=1e-5, atol=1e-6 * float(g.abs().max()))


def test_per_class_training_learns_what_per_pixel_training_learns():
    """The same draws; the sums differ in rounding only, so the losses track
    the per-pixel run's and the held-out reconstruction is as good."""
    cfg = AETrainConfig(epochs=1, min_steps=42, pixels_per_frame=120, max_pixels_per_step=100, seed=2)
    a = train_autoencoder(IdSource(), list(range(6)), cfg)
    b = train_autoencoder(IdSource(), list(range(6)), cfg, per_class=False)
    assert a.steps == b.steps == 42
    np.testing.assert_allclose(a.losses[:10], b.losses[:10], rtol=1e-3)
    assert a.losses[-1] < 0.2 * a.losses[0] and b.losses[-1] < 0.2 * b.losses[0]
    ea, eb = evaluate_autoencoder(a.model, IdSource(), [6, 7]), evaluate_autoencoder(b.model, IdSource(), [6, 7])
    assert abs(ea["cosine_mean"] - eb["cosine_mean"]) < 0.01, (ea, eb)


def test_per_class_training_uses_one_thread_and_restores_the_count():
    """One thread whatever the caller's count (the same weights on every
    machine), and the caller's count back afterwards."""
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        a = train_autoencoder(IdSource(), list(range(6)), CFG)
        assert torch.get_num_threads() == 2
        torch.set_num_threads(1)
        b = train_autoencoder(IdSource(), list(range(6)), CFG)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert _equal_weights(a.model, b.model) and a.losses == b.losses
