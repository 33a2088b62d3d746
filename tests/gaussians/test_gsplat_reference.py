"""The gsplat backend checked without a GPU.

``render(..., backend="gsplat")`` prepares gsplat's arguments
(gsplat_backend.gsplat_arguments) and hands them to a rasterizer. On CUDA
that is ``gsplat.rasterization``; here the same arguments go to gsplat's
pure-torch reference ``gsplat.rendering._rasterization`` on CPU, and the
image is compared with the numba backend. gsplat's code does the projection
(viewmat/K conventions, Jacobian clamp, 0.3 px^2 low-pass, near plane,
3.33-sigma radii), the tile binning and depth sort, the alpha rule and the
background blend; for the parts of its reference that still call CUDA or
nerfacc this file substitutes gsplat's own torch twins (``_isect_tiles``,
``_isect_offset_encode``, ``_spherical_harmonics``) or, where gsplat has
none, a torch transcription of the kernel (``rasterize_to_indices_3dgs``,
RasterizeToIndices3DGS.cu) and of nerfacc's two compositing helpers. Any
other CUDA call fails the test instead of compiling.

Why the tolerance holds: the two rasterizers differ only in the footprint
rule and the alpha cap. gsplat bins a Gaussian into the tiles of its box of
3.33 sigma per axis and then tests every pixel there against alpha >= 1/255;
the numba backend visits the tight box where opacity * G >= 1/255. That
ellipse reaches sqrt(2 ln(255 o)) sigma along an axis, inside 3.33 sigma for
o < 0.9998, so with opacities <= 0.95 both evaluate exactly the same
pixel/Gaussian pairs, and alpha never reaches either cap (0.99 here, 0.999 in
gsplat). What remains is float32 rounding (and a pair whose alpha or
transmittance sits on a threshold within rounding): measured about 1e-7 mean
and 2e-6 max per channel, four orders below the 1e-3 bound. (With opacities
up to 0.9999 the footprint and cap rules do differ: ~1e-5 mean, 2e-2 max.)
"""

from __future__ import annotations

import math
import sys
import types
from dataclasses import replace

import numpy as np
import pytest
import torch

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.camera import Camera
from fpgs_flow.gaussians.render import gsplat_backend, render
from fpgs_flow.gaussians.render.projection import covariance_3d
from fpgs_flow.gaussians.synthetic import random_gaussians

pytest.importorskip("gsplat", reason="gsplat is not installed (pip install 'fpgs-flow[test]')")

TOL = 1e-3
BACKGROUND = (0.2, 0.45, 0.7)


# --- gsplat's torch reference on CPU -----------------------------------------------------------

def _indices_in_range(range_start, range_end, transmittances, means2d, conics, opacities, image_width,
                      image_height, tile_size, isect_offsets, flatten_ids):
    """Torch transcription of gsplat's rasterize_to_indices_3dgs kernel: per
    tile, Gaussians [range_start, range_end) * tile_size^2 of its depth-sorted
    list; a pair counts when sigma >= 0 and alpha = min(0.999, o exp(-sigma))
    >= 1/255; a pixel stops (exclusive) once its transmittance would fall to
    1e-4. Pairs come out pixel-major, front to back, as the kernel's."""
    n = means2d.shape[-2]
    n_img = math.prod(means2d.shape[:-2])
    th, tw = isect_offsets.shape[-2:]
    starts = isect_offsets.reshape(-1).long()
    ends = torch.cat([starts[1:], torch.tensor([flatten_ids.numel()])])
    m2d, con, opa = means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1)
    trans = transmittances.reshape(n_img, -1)
    block = tile_size * tile_size
    gs, px_ids = [], []
    for tile in range(n_img * th * tw):
        img, rest = divmod(tile, th * tw)
        ty, tx = divmod(rest, tw)
        lo = int(starts[tile]) + range_start * block
        hi = min(int(ends[tile]), int(starts[tile]) + range_end * block)
        if lo >= hi:
            continue
        ids = flatten_ids[lo:hi].long()
        ys = torch.arange(ty * tile_size, min((ty + 1) * tile_size, image_height))
        xs = torch.arange(tx * tile_size, min((tx + 1) * tile_size, image_width))
        py, px = (v.reshape(-1) for v in torch.meshgrid(ys, xs, indexing="ij"))
        pix = py * image_width + px
        dx = m2d[ids, 0][None] - (px[:, None] + 0.5)
        dy = m2d[ids, 1][None] - (py[:, None] + 0.5)
        c = con[ids]
        sigma = 0.5 * (c[:, 0] * dx * dx + c[:, 2] * dy * dy) + c[:, 1] * dx * dy
        alpha = torch.clamp_max(opa[ids] * torch.exp(-sigma), 0.999)
        ok = (sigma >= 0) & (alpha >= 1.0 / 255.0)
        next_t = trans[img, pix][:, None] * torch.cumprod(torch.where(ok, 1 - alpha, torch.ones_like(alpha)), 1)
        p, k = torch.nonzero(ok & (next_t > 1e-4), as_tuple=True)  # next_t only falls: exclusive stop
        gs.append(ids[k] % n)
        px_ids.append(pix[p] + img * image_width * image_height)
    if not gs:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty, empty
    g_all, p_all = torch.cat(gs), torch.cat(px_ids)
    order = torch.sort(p_all, stable=True).indices  # pixel-major; stable keeps depth order
    g_all, p_all = g_all[order], p_all[order]
    return g_all, p_all % (image_width * image_height), p_all // (image_width * image_height)


def _nerfacc_stand_in() -> types.ModuleType:
    """nerfacc's two helpers that gsplat's torch ``accumulate`` imports."""
    mod = types.ModuleType("nerfacc")

    def render_weight_from_alpha(alphas, ray_indices=None, n_rays=None, **_):
        assert bool((ray_indices[1:] >= ray_indices[:-1]).all()), "samples must be grouped by ray"
        log_t = torch.log1p(-alphas.double())
        excl = torch.cumsum(log_t, 0) - log_t
        first = torch.ones_like(ray_indices, dtype=torch.bool)
        first[1:] = ray_indices[1:] != ray_indices[:-1]
        ray_start = torch.cummax(torch.where(first, torch.arange(len(first)), 0), 0).values
        trans = torch.exp(excl - excl[ray_start]).to(alphas.dtype)
        return trans * alphas, trans

    def accumulate_along_rays(weights, values, ray_indices, n_rays):
        src = weights[:, None] if values is None else weights[:, None] * values
        return torch.zeros(n_rays, src.shape[1], dtype=src.dtype).index_add_(0, ray_indices, src)

    mod.render_weight_from_alpha = render_weight_from_alpha
    mod.accumulate_along_rays = accumulate_along_rays
    return mod


def _covars_to_quats_scales(covars: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``_rasterization`` takes quats/scales, not ``covars=``: Sigma = R S^2 R^T."""
    from scipy.spatial.transform import Rotation

    lam, vec = torch.linalg.eigh(covars.double())
    vec = vec * torch.where(torch.linalg.det(vec) < 0, -1.0, 1.0)[:, None, None]  # proper rotations
    xyzw = torch.as_tensor(Rotation.from_matrix(vec.numpy()).as_quat())
    return xyzw[:, [3, 0, 1, 2]].to(covars.dtype), lam.clamp_min(0).sqrt().to(covars.dtype)


@pytest.fixture
def reference(monkeypatch):
    """A rasterizer taking ``gsplat.rasterization``'s arguments and running
    ``gsplat.rendering._rasterization`` on CPU."""
    from gsplat import rendering
    from gsplat.cuda import _torch_impl as ti
    from gsplat.cuda import _wrapper

    def no_cuda(name):
        raise AssertionError(f"gsplat's reference reached the CUDA kernel {name!r} on CPU")

    def isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height, packed=False, **_):
        assert not packed
        return ti._isect_tiles(means2d, radii, depths, tile_size, tile_width, tile_height)

    def spherical_harmonics(degree, dirs, coeffs, masks=None):
        out = ti._spherical_harmonics(degree, dirs, coeffs)
        return out if masks is None else out * masks[..., None]

    monkeypatch.setattr(_wrapper, "_make_lazy_cuda_func", no_cuda)
    monkeypatch.setattr(rendering, "isect_tiles", isect_tiles)
    monkeypatch.setattr(rendering, "isect_offset_encode", ti._isect_offset_encode)
    monkeypatch.setattr(rendering, "spherical_harmonics", spherical_harmonics)
    monkeypatch.setattr(_wrapper, "rasterize_to_indices_in_range", _indices_in_range)
    monkeypatch.setitem(sys.modules, "nerfacc", _nerfacc_stand_in())

    def rasterize(**kw):
        assert kw.pop("packed") is False and kw["means"].device.type == "cpu"
        covars = kw.pop("covars")
        if covars is not None:
            kw["quats"], kw["scales"] = _covars_to_quats_scales(covars)
            back, _ = ti._quat_scale_to_covar_preci(kw["quats"], kw["scales"], True, False)
            assert torch.allclose(back, covars, atol=1e-6 * float(covars.abs().max()))
        return rendering._rasterization(**kw)

    return rasterize


@pytest.fixture
def via_reference(reference, monkeypatch):
    """``render(..., backend="gsplat")`` with the reference as its rasterizer."""
    monkeypatch.setattr(gsplat_backend, "gsplat_rasterization", reference)
    return reference


# --- scenes and cameras ----------------------------------------------------------------------

def _scene(deg: int, n: int = 300, seed: int = 0):
    g = random_gaussians(n, sh_degree=deg, seed=seed, log_scale_range=(-3.5, -2.0))
    u = torch.rand(n, generator=torch.Generator().manual_seed(seed + 100)) * 0.9 + 0.05  # opacity in [0.05, 0.95]
    g.opacity_logits = torch.log(u / (1 - u))
    return g


def _cameras() -> list[Camera]:
    base = Camera.look_at([0.3, 0.2, -3.0], [0, 0, 0], width=64, height=48, fov_x_deg=55)
    off = Camera.look_at([1.5, -0.7, -2.4], [0.1, 0, 0], width=64, height=48)
    rolled = Camera.look_at([-2.0, 0.5, -1.8], [0, 0.1, 0], up=(0.4, -1.0, 0.2), width=61, height=47, fov_x_deg=65)
    top = Camera.look_at([0.2, -3.0, -0.4], [0, 0, 0], up=(0.0, 0.0, -1.0), width=64, height=48, fov_x_deg=50)
    behind = Camera.look_at([0.5, 0.3, 2.8], [0, 0, 0], width=64, height=48)
    return [base,
            replace(off, fx=60.0, fy=75.0, cx=20.3, cy=30.7),  # anisotropic, principal point far off centre
            rolled,
            replace(top, cx=40.0, cy=18.5),
            replace(behind, fx=40.0, fy=38.0, cx=35.2, cy=21.9)]  # wide, seen from the other side


def _instances(g):
    """Instance 3 moved by a rotation, translation and baked non-uniform
    scale (as KITTI-360 boxes); instance 5 has no pose (hidden)."""
    ids = torch.full((g.n,), -1, dtype=torch.int64)
    ids[:80], ids[80:120] = 3, 5
    g.instance_ids = ids
    c, s = math.cos(0.6), math.sin(0.6)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.diag([1.3, 0.8, 1.1])
    m[:3, 3] = [0.25, -0.1, 0.3]
    return {3: m}


def _mad(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().mean())


def _compare(g, cams, transforms=None):
    feats = torch.randn(g.n, 2, generator=torch.Generator().manual_seed(7))
    rows, maxes = [], []
    for cam in cams:
        kw = dict(features=feats, background=BACKGROUND, instance_transforms=transforms)
        ref, out = render(g, cam, backend="cpu", **kw), render(g, cam, backend="gsplat", **kw)
        assert ref.alpha.max() > 0.5 and ref.alpha.mean() > 0.05  # the view is not empty
        both = (ref.alpha > 0.2) & (out.alpha > 0.2)  # expected depth is a ratio: only where there is coverage
        rows.append({"rgb": _mad(out.rgb, ref.rgb), "alpha": _mad(out.alpha, ref.alpha),
                     "features": _mad(out.features, ref.features),
                     "depth": _mad(out.depth[both], ref.depth[both])})
        maxes.append(float((out.rgb - ref.rgb).abs().max()))
    return rows, maxes


def _report(name, rows, maxes):
    print()
    for i, (r, mx) in enumerate(zip(rows, maxes)):
        print(f"gsplat reference vs numba [{name}] camera {i}: mean |diff| "
              + " ".join(f"{k}={v:.2e}" for k, v in r.items()) + f" (max |diff| rgb {mx:.2e})")


# --- the checks ------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["sh0", "sh3", "sh3_instances"])
def test_gsplat_arguments_through_reference_match_numba(via_reference, case):
    g = _scene(deg=0 if case == "sh0" else 3)
    transforms = _instances(g) if case == "sh3_instances" else None
    rows, maxes = _compare(g, _cameras(), transforms)
    _report(case, rows, maxes)
    for r in rows:
        assert all(v <= TOL for v in r.values()), r


def test_gsplat_sh_convention_matches(reference):
    """gsplat evaluating the raw SH coefficients itself (sh_degree=3, as it
    does for a gsplat-trained scene) gives fpgs-flow's colours."""
    g = _scene(deg=3, seed=1)
    rows, maxes = [], []
    for cam in _cameras():
        ref = render(g, cam, backend="cpu", background=BACKGROUND)
        covars = covariance_3d(g.quats, g.log_scales)
        args = gsplat_backend.gsplat_arguments(g.means, covars, torch.sigmoid(g.opacity_logits), g.sh[:, 0],
                                               cam, torch.tensor(BACKGROUND))
        args.update(colors=g.sh, sh_degree=3)  # raw (N, 16, 3) coefficients instead of our colour channels
        img, alpha, _ = reference(**args)
        rows.append({"rgb": _mad(img[0], ref.rgb), "alpha": _mad(alpha[0, ..., 0], ref.alpha)})
        maxes.append(float((img[0] - ref.rgb).abs().max()))
    _report("gsplat evaluates SH", rows, maxes)
    for r in rows:
        assert all(v <= TOL for v in r.values()), r


def test_comparison_catches_convention_errors(reference, monkeypatch):
    """The check can fail: a camera-to-world viewmat or a principal point half
    a pixel off (a pixel-centre convention slip) exceeds the tolerance."""
    g, cam = _scene(deg=3), _cameras()[1]
    ref = render(g, cam, backend="cpu", background=BACKGROUND)

    def shifted(**kw):
        ks = kw["Ks"].clone()
        ks[:, :2, 2] += 0.5
        return reference(**{**kw, "Ks": ks})

    errors = {}
    for name, fn in (("cam_to_world", lambda **kw: reference(**{**kw, "viewmats": torch.linalg.inv(kw["viewmats"])})),
                     ("half_pixel", shifted)):
        monkeypatch.setattr(gsplat_backend, "gsplat_rasterization", fn)
        errors[name] = _mad(render(g, cam, backend="gsplat", background=BACKGROUND).rgb, ref.rgb)
    print(f"deliberate convention errors, mean |diff| rgb: {errors}")
    assert all(v > 3 * TOL for v in errors.values()), errors


def test_cuda_rasterizer_refuses_cpu_tensors_without_compiling():
    g = _scene(deg=0, n=10)
    loaded_before = "gsplat.cuda._backend" in sys.modules
    with pytest.raises(UserInputError, match="needs CUDA tensors .*backend='cpu'"):
        render(g, _cameras()[0], backend="gsplat")
    assert loaded_before or "gsplat.cuda._backend" not in sys.modules  # nothing loaded or built the extension


def test_rasterizer_is_injectable_directly(reference):
    g, cam = _scene(deg=0, n=50), _cameras()[0]
    cols = torch.cat([torch.rand(g.n, 3), torch.zeros(g.n, 1)], 1)
    img, alpha, meta = gsplat_backend.rasterize_gsplat(g.means, covariance_3d(g.quats, g.log_scales),
                                                       torch.sigmoid(g.opacity_logits), cols, cam,
                                                       torch.zeros(4), rasterizer=reference)
    assert img.shape == (48, 64, 4) and alpha.shape == (48, 64) and meta["radii"].shape == (g.n,)
    assert bool(meta["visible"].any())
    with pytest.raises(ValueError, match="background must have 4 channels"):
        gsplat_backend.gsplat_arguments(g.means, covariance_3d(g.quats, g.log_scales), g.opacity_logits, cols,
                                        cam, torch.zeros(3))

