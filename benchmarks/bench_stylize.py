"""Benchmark of the streamed stylisation (issue 7 "Must show").

Builds a synthetic N-Gaussian store (default 10M, SH degree 3, 16-d latents),
a random AE decoder with the official architecture (16 -> 512 x4 -> 384), a
3-reference x 10-cluster dictionary, builds the scene cache once, then
stylises two styles (2 iterations each) in float32 and the second once more
with ``precision: bfloat16`` (its time, and how far its colours are from the
float32 ones). Prints one JSON object: peak RSS,
scene-cache seconds, seconds per style (the stylised store and its .ply,
written from the scene's .ply template as the stage does), Gaussians/s, FLOP rate reached and
its fraction of this machine's float32 matmul rate measured in the same run,
and the time to cluster one 448x448 reference's 113x113 tokens.

    .venv/bin/python benchmarks/bench_stylize.py --n 10000000 --workdir /tmp/bench_style
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import time
from pathlib import Path

import numpy as np
import torch


def matmul_gflops(size: int = 2048, reps: int = 7) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t)
    return 2 * size**3 / statistics.median(ts) / 1e9


def same_shape_gflops(nets, rank: int, t_rows: int, backend: str = "mkl") -> float:
    """float32 matmul GFLOP/s on the transfer kernel's layer shapes (its fused
    3->64 input layer, MLP VGGNet, the attention logits and style lookup, the
    decoder) at its sub-chunk rows, measured now (issue 35's roofline), with
    MKL (``torch.mm``) or oneDNN (the kernel's own matmuls, where torch has them)."""
    from roofline import linear_chain_gflops

    from fpgs_flow.style.transfer import COMPUTE_ROWS

    m, dec = nets.mlp_vgg.model, nets.decoder
    c = m[5].out_features
    shapes = [(3, m[1].out_features), (m[3].in_features, m[3].out_features), (m[5].in_features, c), (rank, t_rows),
              (t_rows, 2 * c), (dec.hidden.in_features, dec.hidden.out_features), (dec.out.in_features, dec.out.out_features)]
    return linear_chain_gflops(shapes, COMPUTE_ROWS, backend=backend)


def rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def make_store(path: Path, n: int, sh_degree: int, seed: int = 0):
    from fpgs_flow.gaussians.layout import num_sh_rest
    from fpgs_flow.gaussians.store import GaussianStore

    st = GaussianStore.create(path, n, sh_degree=sh_degree, latent_dim=16)
    rng = np.random.default_rng(seed)
    k = num_sh_rest(sh_degree)
    for s, e in st.shard_ranges():
        m = e - s
        st.write_rows(s, {
            "means": rng.normal(size=(m, 3)).astype(np.float32),
            "log_scales": rng.normal(-4, 0.5, (m, 3)).astype(np.float32),
            "quats": rng.normal(size=(m, 4)).astype(np.float32),
            "opacity_logits": rng.normal(0, 2, m).astype(np.float32),
            "sh_dc": rng.normal(0, 0.8, (m, 3)).astype(np.float32),
            "sh_rest": rng.normal(0, 0.05, (m, k, 3)).astype(np.float32),
            "latents": rng.normal(size=(m, 16)).astype(np.float32),
        })
    return st


def ae_decoder(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    dims = [16, 512, 512, 512, 512, 384]
    layers: list[torch.nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [torch.nn.Linear(a, b), torch.nn.ReLU()]
    return torch.nn.Sequential(*layers[:-1]).eval()


def structured_tokens(h: int, w: int, d: int, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, d))
    lab = rng.integers(0, k, (h // 8 + 1, w // 8 + 1)).repeat(8, 0).repeat(8, 1)[:h, :w]
    return (centres[lab] + 0.3 * rng.normal(size=(h, w, d))).astype(np.float32)


def rgb_difference(a: Path, b: Path) -> dict:
    """Mean, 99th percentile and max absolute difference of the rendered base
    colours (clamp(C0 dc + 0.5)) of two stylised stores, chunk by chunk."""
    from fpgs_flow.gaussians.store import GaussianStore
    from fpgs_flow.gaussians.layout import SH_C0

    sa, sb = GaussianStore.open(a), GaussianStore.open(b)
    total, count, worst, p99 = 0.0, 0, 0.0, []
    for (s, e) in sa.shard_ranges():
        x = np.clip(SH_C0 * sa.read(["sh_dc"], s, e)["sh_dc"] + 0.5, 0, 1)
        y = np.clip(SH_C0 * sb.read(["sh_dc"], s, e)["sh_dc"] + 0.5, 0, 1)
        d = np.abs(x - y)
        total, count, worst = total + float(d.sum()), count + d.size, max(worst, float(d.max()))
        p99.append(float(np.quantile(d, 0.99)))
    return {"mean": total / count, "p99_of_shards_max": max(p99), "max": worst}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--sh-degree", type=int, default=3)
    ap.add_argument("--rank", type=int, default=32)
    ap.add_argument("--workdir", default="/tmp/fpgs_bench_stylize")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--no-ply", dest="ply", action="store_false",
                    help="time the stylised store only (the stage also writes a .ply per style)")
    ap.add_argument("--no-bfloat16", dest="bf16", action="store_false",
                    help="skip the third style, the second one again with precision bfloat16")
    args = ap.parse_args()

    from fpgs_flow.style.dictionary import build_image_dictionary
    from fpgs_flow.style.networks import load_style_nets
    from fpgs_flow.style.kernel import bf16_matmul_supported
    from fpgs_flow.style.options import StylizeOptions
    from fpgs_flow.style.scene_cache import build_scene_cache
    from fpgs_flow.style.transfer import stylize_store
    from fpgs_flow.style.vgg import mlp_vgg_pixels

    from fpgs_flow import allocator

    allocator.apply()  # the malloc settings of the CLI and the engine's workers, where the stage runs
    torch.set_num_threads(2)
    work = Path(args.workdir)
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    res: dict = {"n": args.n, "sh_degree": args.sh_degree, "rank": args.rank, "threads": torch.get_num_threads()}
    res["matmul_gflops_before"] = matmul_gflops()

    nets, _ = load_style_nets(allow_download=False)
    enc = lambda x: mlp_vgg_pixels(nets.mlp_vgg, x)  # noqa: E731
    # 3 references x 10 clusters; clustering time of one 448x448 reference (113x113 tokens)
    parts, cluster_s = [], []
    rng = np.random.default_rng(1)
    for i in range(3):
        img = rng.integers(0, 255, (448, 448, 3), dtype=np.uint8)
        tok = structured_tokens(113, 113, 384, 10, seed=i)
        d, _, t = build_image_dictionary(img, lambda im, lm, tok=tok: tok, enc, clusters=10, source=f"ref{i}")
        parts.append(d)
        cluster_s.append(t["cluster_s"])
    from fpgs_flow.style.dictionary import StyleDictionary

    dictionary = StyleDictionary.concat(parts)
    res["dictionary_rows"] = dictionary.size
    same_before = same_shape_gflops(nets, args.rank, dictionary.size)
    onednn = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
    onednn_before = same_shape_gflops(nets, args.rank, dictionary.size, "onednn") if onednn else None
    res["cluster_seconds_per_reference"] = cluster_s

    t = time.perf_counter()
    store = make_store(work / "scene", args.n, args.sh_degree)
    res["make_store_s"] = time.perf_counter() - t
    t = time.perf_counter()
    with torch.no_grad():
        cache = build_scene_cache(store, work / "cache", nets=nets, ae_decode=ae_decoder(), rank=args.rank)
    res["scene_cache_s"] = time.perf_counter() - t
    t = time.perf_counter()
    template = work / "template.ply"
    if args.ply:  # the stage writes the scene's own .ply once with the cache
        from fpgs_flow.gaussians.ply import export_ply

        export_ply(store, template)
    res["ply_template_s"] = time.perf_counter() - t
    res["explained_variance"] = cache.group.attrs["explained_variance"]
    res["rss_after_cache_gb"] = rss_gb()

    styles, cpu_seconds = [], []
    # two styles in float32 (the second is the "extra style"), then with --bfloat16 the
    # second again in bfloat16, compared colour by colour with its float32 result
    runs = [(0, "float32"), (1, "float32")] + ([(1, "bfloat16")] if args.bf16 else [])
    for j, (k, precision) in enumerate(runs):
        d = StyleDictionary.concat(parts[k:] + parts[:k])  # a different style each time
        cpu0 = time.process_time()
        with torch.no_grad():
            _, rep = stylize_store(store, work / f"out{j}", d, nets, cache=cache,
                                   options=StylizeOptions(iterations=2, precision=precision),
                                   ply_path=work / f"out{j}.ply" if args.ply else None, ply_template=template)
        cpu_seconds.append(time.process_time() - cpu0)  # every thread of this process
        styles.append(rep)
        if args.ply:
            res["ply_bytes"] = (work / f"out{j}.ply").stat().st_size
            (work / f"out{j}.ply").unlink()
        if j == 0:
            shutil.rmtree(work / f"out{j}", ignore_errors=True)
    if args.bf16:
        res["bfloat16_native"] = bf16_matmul_supported()
        res["bfloat16_extra_style_seconds"] = styles[2].seconds
        res["bfloat16_extra_style_pass_seconds"] = styles[2].pass_seconds
        res["bfloat16_rgb_difference"] = rgb_difference(work / "out1", work / "out2")
        styles = styles[:2]
    for j in range(1, len(runs)):
        shutil.rmtree(work / f"out{j}", ignore_errors=True)
    rep = styles[-1]
    res["style_seconds"] = [r.seconds for r in styles]
    res["extra_style_seconds"] = rep.seconds
    res["extra_style_pass_seconds"] = rep.pass_seconds
    res["outside_passes_seconds"] = rep.seconds - sum(rep.pass_seconds)  # the .ply is written in the last pass
    res["gaussians_per_s_per_iteration"] = rep.gaussians_per_s
    res["gaussians_per_s_end_to_end"] = rep.n / rep.seconds
    res["matmul_gflop"] = rep.flops / 1e9
    res["gflops_reached"] = rep.flops / rep.seconds / 1e9  # over the whole style, .ply included
    res["matmul_gflops_after"] = matmul_gflops()
    ref = max(res["matmul_gflops_before"], res["matmul_gflops_after"])
    res["fraction_of_matmul_rate"] = res["gflops_reached"] / ref
    # small shapes suffer most from a shared machine: measured before and after too, the better taken
    res["matmul_gflops_same_shapes_before_after"] = [same_before, same_shape_gflops(nets, args.rank, dictionary.size)]
    res["fraction_of_same_shape_matmul_rate"] = res["gflops_reached"] / max(res["matmul_gflops_same_shapes_before_after"])
    if onednn:
        res["onednn_gflops_same_shapes_before_after"] = [onednn_before, same_shape_gflops(nets, args.rank, dictionary.size, "onednn")]
        res["fraction_of_same_shape_onednn_rate"] = res["gflops_reached"] / max(res["onednn_gflops_same_shapes_before_after"])
    # CPU time: what the style cost this machine, whoever else ran on it (the wall time
    # above is also the share of the cores the other processes left)
    res["extra_style_cpu_seconds"] = cpu_seconds[len(styles) - 1]
    res["gflop_per_cpu_second"] = rep.flops / res["extra_style_cpu_seconds"] / 1e9
    # against one thread's share of the references: what the kernel makes of the CPU time it gets
    per_core = {"mkl": max(res["matmul_gflops_same_shapes_before_after"]) / res["threads"]}
    if onednn:
        per_core["onednn"] = max(res["onednn_gflops_same_shapes_before_after"]) / res["threads"]
    res["fraction_of_same_shape_rate_per_cpu_second"] = {k: res["gflop_per_cpu_second"] / v for k, v in per_core.items()}
    res["peak_rss_gb"] = rss_gb()
    res["targets"] = {"peak_rss_gb<=3": res["peak_rss_gb"] <= 3.0, "extra_style_s<=30": rep.seconds <= 30.0,
                      "bfloat16_extra_style_s<=30": res.get("bfloat16_extra_style_seconds", float("inf")) <= 30.0,
                      "cluster_s<1": max(cluster_s) < 1.0}
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
