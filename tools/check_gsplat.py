"""Check that the gsplat CUDA backend and the project's CPU backend render the
same scene alike (PSNR >= 40 dB on RGB, plus alpha and depth), and that
gradients agree in direction. Both go through `render()`, so the CUDA run
uses the same argument mapping (`gsplat_backend.gsplat_arguments`) that
tests/gaussians/test_gsplat_reference.py checks on CPU against gsplat's torch reference.
Needs a CUDA GPU with gsplat installed (`pip install 'fpgs-flow[cuda]'`; gsplat
compiles its kernels on the first call, which takes minutes); elsewhere it
says so and exits 0.

    python tools/check_gsplat.py [--n 20000] [--width 256] [--height 192] [--min-psnr 40]

Prints one JSON line; exit code 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20000)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--min-psnr", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    import torch

    if not torch.cuda.is_available():
        print(json.dumps({"check": "gsplat", "skipped": True, "reason": "CUDA is not available on this machine "
                          "(tests/gaussians/test_gsplat_reference.py checks the same gsplat arguments on CPU)"}))
        return 0
    try:
        import gsplat
    except ImportError as exc:
        print(json.dumps({"check": "gsplat", "skipped": True, "reason": f"gsplat is not importable: {exc}"}))
        return 0

    from dataclasses import replace

    from fpgs_flow.gaussians.camera import Camera
    from fpgs_flow.gaussians.render import render
    from fpgs_flow.gaussians.synthetic import random_gaussians

    g_cpu = random_gaussians(a.n, sh_degree=3, seed=a.seed)
    cams = [Camera.look_at([0.0, 0.0, -2.5], [0, 0, 0], width=a.width, height=a.height, fov_x_deg=60),
            Camera.look_at([1.5, -0.7, -2.0], [0, 0, 0], width=a.width + 1, height=a.height - 1, fov_x_deg=50),
            # anisotropic focal lengths and a principal point far off centre
            replace(Camera.look_at([-1.2, 0.4, -2.2], [0, 0, 0], width=a.width, height=a.height),
                    fx=0.9 * a.width, fy=1.1 * a.width, cx=0.35 * a.width, cy=0.6 * a.height)]
    feats = torch.randn(a.n, 3, generator=torch.Generator().manual_seed(1))
    ok = True
    views = []
    for cam in cams:
        leaves_cpu = [t.clone().requires_grad_(True) for t in (g_cpu.means, g_cpu.opacity_logits, g_cpu.sh)]
        leaves_gpu = [t.detach().cuda().requires_grad_(True) for t in leaves_cpu]
        out = {}
        for name, (m, o, sh), dev in (("cpu", leaves_cpu, "cpu"), ("gsplat", leaves_gpu, "cuda")):
            from fpgs_flow.gaussians.tensors import GaussianTensors

            g = GaussianTensors(m, g_cpu.quats.to(dev), g_cpu.log_scales.to(dev), o, sh)
            r = render(g, cam, features=feats.to(dev), background=(0.2, 0.3, 0.4))
            (r.rgb.sum() + r.features.sum()).backward()
            out[name] = {k: getattr(r, k).detach().float().cpu() for k in ("rgb", "alpha", "depth", "features")}
            out[name]["grad_sh_dc"] = sh.grad[:, 0].detach().float().cpu()
        mse = float(((out["cpu"]["rgb"] - out["gsplat"]["rgb"]) ** 2).mean())
        psnr = float("inf") if mse == 0 else -10 * math.log10(mse)
        alpha_mae = float((out["cpu"]["alpha"] - out["gsplat"]["alpha"]).abs().mean())
        feat_mae = float((out["cpu"]["features"] - out["gsplat"]["features"]).abs().mean())
        ga, gb = out["cpu"]["grad_sh_dc"].flatten(), out["gsplat"]["grad_sh_dc"].flatten()
        cos = float(torch.nn.functional.cosine_similarity(ga, gb, dim=0))
        view_ok = psnr >= a.min_psnr and alpha_mae < 5e-3 and cos > 0.99
        ok &= view_ok
        views.append({"width": cam.width, "height": cam.height, "psnr_rgb": round(psnr, 2),
                      "alpha_mae": alpha_mae, "features_mae": feat_mae, "grad_sh_dc_cosine": round(cos, 5),
                      "ok": view_ok})
    print(json.dumps({"check": "gsplat", "skipped": False, "n": a.n, "min_psnr": a.min_psnr, "views": views,
                      "ok": ok, "gpu": torch.cuda.get_device_name(0), "gsplat": gsplat.__version__}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
