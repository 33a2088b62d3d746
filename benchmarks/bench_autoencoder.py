"""Seconds a step of the ``autoencoder`` stage's training, per way of running it.

Trains as the stage does (its frames, held-out split and schedule) on a
feature store, each way in turn (alternated ``--repeat`` times, so both see
the same load), and prints one JSON line per run: wall and CPU seconds a
step (``time.process_time``, all threads), the load average, the held-out
metrics of ``evaluate_autoencoder`` and, with ``--reference``, whether the
weights are bit-identical to a saved autoencoder's.

- ``per_class``: a class-id store's steps on each distinct class once,
  weighted by its pixels (what the stage runs);
- ``per_pixel``: the same draws run pixel by pixel (before issue 34's fix).

    python benchmarks/bench_autoencoder.py --features WORKSPACE/artifacts/features \\
        --params '{"epochs": 2, "min_steps": 120, "max_pixels_per_step": 2048, "max_steps": 1000}' \\
        [--ways per_pixel,per_class] [--repeat 2] [--seeds 0] [--threads 1] [--reference autoencoder.pt]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _store(path: Path):  # type: ignore[no-untyped-def]
    from fpgs_flow.semantics.features import FeatureStore

    found = [path] if (path / "zarr.json").is_file() else sorted(p.parent for p in path.rglob("features.zarr/zarr.json"))
    if len(found) != 1:
        raise SystemExit(f"{path}: expected one feature store below, found {len(found)}")
    return FeatureStore.open(found[0])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", type=Path, required=True, help="a feature store, or a folder holding one")
    ap.add_argument("--params", default="{}", help="the autoencoder stage's params (JSON)")
    ap.add_argument("--ways", default="per_pixel,per_class")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--reference", type=Path, help="an autoencoder.pt to compare the weights with")
    a = ap.parse_args(argv)

    import torch

    from fpgs_flow.semantics.autoencoder import evaluate_autoencoder, load_autoencoder, train_autoencoder
    from stages.autoencoder import AutoencoderParams, _Frames, _split

    if a.threads:
        torch.set_num_threads(a.threads)
    params = AutoencoderParams(**json.loads(a.params))
    frames = _Frames([_store(a.features)])
    train, test = _split(frames, params.holdout_every)
    ref = load_autoencoder(a.reference).state_dict() if a.reference else None
    for _ in range(a.repeat):
        for seed in (int(s) for s in a.seeds.split(",")):
            for way in a.ways.split(","):
                cfg = params.train_config().model_copy(update={"seed": seed})
                load0 = os.getloadavg()[0]
                w0, c0 = time.perf_counter(), time.process_time()
                res = train_autoencoder(frames, train, cfg, per_class=way == "per_class")
                wall, cpu = time.perf_counter() - w0, time.process_time() - c0
                ev = evaluate_autoencoder(res.model, frames, test)
                row = {"way": way, "seed": seed, "threads": torch.get_num_threads(), "steps": res.steps,
                       "s_per_step": round(wall / res.steps, 5), "cpu_s_per_step": round(cpu / res.steps, 5),
                       "train_s": round(wall, 2), "load": [round(load0, 2), round(os.getloadavg()[0], 2)],
                       "final_loss": res.losses[-1], **{f"heldout_{k}": v for k, v in ev.items()}}
                if ref is not None:
                    row["weights_equal_reference"] = all(torch.equal(v, ref[k]) for k, v in res.model.state_dict().items())
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
