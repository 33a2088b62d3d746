"""The streamed transfer's compute threads: the same colours on one thread as on two."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import fpgs_flow.style.transfer as transfer
from fpgs_flow.style.kernel import linear_act, onednn_linear_available
from fpgs_flow.style.options import StylizeOptions
from fpgs_flow.style.scene_cache import build_scene_cache
from fpgs_flow.style.workers import ChunkWorkers
from support.style_models import make_store, random_dictionary, random_nets


@pytest.mark.parametrize("content_stats", ["global", "matched"])
def test_two_threads_give_the_one_thread_colours(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, content_stats: str) -> None:
    # several shards, several cache pieces per shard, a last sub-chunk of another size, and
    # transparent Gaussians left out of the statistics
    monkeypatch.setattr(transfer, "PIECE_ROWS", 160)
    store = make_store(tmp_path / "in", 1500, chunk_rows=320, seed=7)
    nets = random_nets(3)
    ae = torch.nn.Sequential(torch.nn.Linear(16, 64), torch.nn.ReLU(), torch.nn.Linear(64, 384)).eval()
    opts = StylizeOptions(iterations=3, temperature=5.0, content_stats=content_stats, opacity_threshold=0.3)
    saved = torch.get_num_threads()
    outs = []
    try:
        with torch.no_grad():
            cache = build_scene_cache(store, tmp_path / "cache", nets=nets, ae_decode=ae, rank=None, chunk_rows=320)
            for threads in (1, 2):
                torch.set_num_threads(threads)
                out, _ = transfer.stylize_store(store, tmp_path / f"out{threads}", random_dictionary(9, seed=1), nets,
                                                cache=cache, options=opts, chunk_rows=48)
                assert torch.get_num_threads() == threads  # the workers' setting does not leak out
                outs.append(out.read(["sh_dc"])["sh_dc"])
    finally:
        torch.set_num_threads(saved)
    np.testing.assert_array_equal(outs[0], outs[1])  # each sub-chunk on one thread either way
    assert np.abs(outs[0] - store.read(["sh_dc"])["sh_dc"]).max() > 0.1


def test_workers_keep_order_and_raise_the_callers_error() -> None:
    with ChunkWorkers(2) as workers:
        assert list(workers.map(lambda i: i * i, range(50))) == [i * i for i in range(50)]
        jobs = [workers.submit(lambda i: 1 // (i - 3), i) for i in range(6)]
        assert jobs[0].result() == -1
        with pytest.raises(ZeroDivisionError):
            jobs[3].result()


@pytest.mark.parametrize("act", ["none", "relu", "sigmoid"])
def test_linear_act_is_the_plain_layer(act: str) -> None:
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(300, 20, generator=g), torch.randn(7, 20, generator=g), torch.randn(7, generator=g)
    want = {"none": lambda t: t, "relu": torch.relu, "sigmoid": torch.sigmoid}[act](x @ w.T + b)
    torch.testing.assert_close(linear_act(x, w, b, act), want, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(linear_act(x, w, None, act), linear_act(x, w, torch.zeros(7), act), atol=1e-6, rtol=0)
    assert isinstance(onednn_linear_available(), bool)
