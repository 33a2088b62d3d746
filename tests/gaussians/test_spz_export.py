"""``.spz`` export (issue 38): our writer against our reader, against the
format's bytes read by hand, and against @playcanvas/splat-transform (npm,
installed once per session into pytest's cache; those tests are skipped
with the reason where npm is missing or the install fails)."""

from __future__ import annotations

import gzip
import struct

import numpy as np
import pytest
import torch
from support.export_pipelines import export_project
from support.splat_transform import convert as _convert
from support.splat_transform import ply_fields as _ply_fields
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.ply import export_ply
from fpgs_flow.gaussians.spz import COLOR_SCALE, export_spz, read_spz
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.tensors import GaussianTensors


def _scene(n: int = 3000, degree: int = 3, seed: int = 0, extent: float = 40.0) -> GaussianTensors:
    """Random Gaussians over the range the format holds, with the awkward
    cases in the first rows: a zero and a negative-w quaternion, opacities
    near 0 and 1, the largest and smallest scales kept."""
    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(n, 4)).astype(np.float32)
    quats[0] = 0.0
    quats[1] = [-0.9, 0.1, -0.3, 0.2]
    logits = rng.normal(size=n).astype(np.float32) * 3
    logits[2], logits[3] = -12.0, 12.0
    log_scales = rng.uniform(-9.5, 5.5, (n, 3)).astype(np.float32)
    sh = (rng.normal(size=(n, (degree + 1) ** 2, 3)) * 0.3).astype(np.float32)
    sh[:, 0] *= 3.0
    return GaussianTensors(means=torch.tensor(rng.uniform(-extent, extent, (n, 3)).astype(np.float32)),
                           quats=torch.tensor(quats), log_scales=torch.tensor(log_scales),
                           opacity_logits=torch.tensor(logits), sh=torch.tensor(sh))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> GaussianStore:
    return _scene().to_store(tmp_path_factory.mktemp("spz") / "scene.zarr", chunk_rows=1024)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x.astype(np.float64)))


def _unit(q: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(norm > 0, q / np.maximum(norm, 1e-30), np.array([1.0, 0, 0, 0]))


def assert_within_quantisation(got: dict[str, np.ndarray], ref: dict[str, np.ndarray], bits: int, version: int) -> None:
    """``got`` (fields read back from a .spz) equals the store's ``ref``
    within half a quantisation step of each attribute (plus float slack)."""
    assert np.abs(got["means"] - ref["means"]).max() <= 0.5 / (1 << bits) + 1e-6
    assert np.abs(_sigmoid(got["opacity_logits"]) - _sigmoid(ref["opacity_logits"])).max() <= 0.5 / 255 + 1e-6
    # colours: a DC step is 1/255 of the colour after the format's 0.15 scale (clamped past
    # +-3.3, far outside 0..1); log scales in steps of 1/16 over -10..5.94
    dc_max = 127.5 / (255 * COLOR_SCALE)
    assert np.abs(got["sh_dc"] - np.clip(ref["sh_dc"], -dc_max, dc_max)).max() <= 0.5 / (255 * COLOR_SCALE) + 1e-5
    assert np.abs(got["log_scales"] - np.clip(ref["log_scales"], -10, 255 / 16 - 10)).max() <= 0.5 / 16 + 1e-6
    dot = np.abs((_unit(got["quats"]) * _unit(ref["quats"])).sum(axis=1))
    # smallest three: 9 bits over +-sqrt(1/2); version 2: 8 bits over +-1 for x y z
    assert 1.0 - dot.min() <= (4e-6 if version >= 3 else 5e-3)  # a turn of at most 0.33 or 11.5 degrees
    if ref["sh_rest"].shape[1]:
        err = np.abs(got["sh_rest"] - np.clip(ref["sh_rest"], -1, 1)).max(axis=(0, 2))
        # bucket halves: 8/128 for degree 1 (5 bits), 16/128 after (4 bits), plus the 1/128 rounding
        assert err[:3].max() <= 4.5 / 128 + 1e-6 and err[3:].max() <= 8.5 / 128 + 1e-6


# ----------------------------------------------------------------------------- own reader, no npm


@pytest.mark.parametrize("version", [2, 3])
def test_round_trip_within_quantisation(store, tmp_path, version):
    out = tmp_path / "scene.spz"
    result = export_spz(store, out, version=version)
    assert (result.n, result.sh_degree, result.version, result.fractional_bits) == (store.n, 3, version, 12)
    ref = store.read()
    assert result.clamped["sh_dc"] == int((np.abs(ref["sh_dc"]) > 127.5 / (255 * COLOR_SCALE) + 1e-3).any(1).sum())
    # SH: -1..127/128 is held
    outside = [int((np.abs(ref["sh_rest"]) > bound).any((1, 2)).sum()) for bound in (1.0 + 1e-3, 127 / 128 - 1e-3)]
    assert outside[0] <= result.clamped["sh_rest"] <= outside[1] and result.clamped.keys() == {"sh_dc", "sh_rest"}
    back = read_spz(out)
    assert (back.n, back.version, back.sh_degree, back.fractional_bits) == (store.n, version, 3, 12)
    assert_within_quantisation(back.fields, store.read(), 12, version)
    # the zero quaternion is the identity, not a half turn (version 2 has no exact zero: 127.5 is a tie)
    assert np.allclose(back.fields["quats"][0], [1, 0, 0, 0], atol=1e-6 if version == 3 else 5e-3)


def test_bytes_on_disk_follow_the_format(store, tmp_path):
    """Read by hand, not through our reader: gzip, the 16-byte header, then
    positions in the right-up-back frame (y and z negated) as 24-bit fixed
    point, then alphas, colours and scales as the format's formulas give."""
    out = tmp_path / "scene.spz"
    export_spz(store, out)
    raw = gzip.decompress(out.read_bytes())
    magic, version, n, degree, bits, flags, reserved = struct.unpack_from("<IIIBBBB", raw)
    assert (magic, version, n, degree, bits, flags, reserved) == (0x5053474E, 3, store.n, 3, 12, 0, 0)
    assert len(raw) == 16 + n * (9 + 1 + 3 + 3 + 4 + 45)
    ref = store.read()
    b = np.frombuffer(raw, np.uint8, offset=16)
    pos = b[:9 * n].reshape(n, 3, 3).astype(np.int64)
    fixed = pos[..., 0] | pos[..., 1] << 8 | pos[..., 2] << 16
    fixed = np.where(fixed >= 1 << 23, fixed - (1 << 24), fixed)
    assert np.abs(fixed / 4096.0 - ref["means"] * [1, -1, -1]).max() <= 0.5 / 4096 + 1e-6
    alphas = b[9 * n:10 * n]
    assert np.abs(alphas - _sigmoid(ref["opacity_logits"]) * 255).max() <= 0.5 + 1e-4
    colours = b[10 * n:13 * n].reshape(n, 3)
    assert np.abs(colours - np.clip(ref["sh_dc"] * COLOR_SCALE * 255 + 127.5, 0, 255)).max() <= 0.5 + 1e-3
    scales = b[13 * n:16 * n].reshape(n, 3)
    assert np.abs(scales - (ref["log_scales"] + 10) * 16).max() <= 0.5 + 1e-3


def test_dc_only_and_zeroed_sh_keep_their_degree(tmp_path):
    """A degree-0 store gives a degree-0 .spz (no SH bytes); a stylised store
    whose higher SH were zeroed keeps its degree, with exact zeros."""
    dc_only = _scene(500, degree=0, seed=1).to_store(tmp_path / "dc.zarr")
    export_spz(dc_only, tmp_path / "dc.spz")
    back = read_spz(tmp_path / "dc.spz")
    assert back.sh_degree == 0 and back.fields["sh_rest"].shape == (500, 0, 3)
    assert_within_quantisation(back.fields, dc_only.read(), back.fractional_bits, 3)
    g = _scene(500, degree=3, seed=2)
    g.sh[:, 1:] = 0.0
    zeroed = g.to_store(tmp_path / "zeroed.zarr")
    export_spz(zeroed, tmp_path / "zeroed.spz")
    back = read_spz(tmp_path / "zeroed.spz")
    assert back.sh_degree == 3 and not back.fields["sh_rest"].any()
    # 45 zero bytes a Gaussian (the value 128) cost next to nothing after gzip
    assert (tmp_path / "zeroed.spz").stat().st_size < 1.2 * (tmp_path / "dc.spz").stat().st_size


def test_fractional_bits_follow_the_extent(tmp_path):
    big = _scene(300, seed=3, extent=5000.0).to_store(tmp_path / "big.zarr")
    result = export_spz(big, tmp_path / "big.spz")
    assert result.fractional_bits == 10  # 5000 * 2^11 would pass the 24-bit range
    assert_within_quantisation(read_spz(tmp_path / "big.spz").fields, big.read(), 10, 3)
    huge = _scene(10, seed=4, extent=1e6).to_store(tmp_path / "huge.zarr")
    with pytest.raises(UserInputError, match="huge.zarr: positions reach"):
        export_spz(huge, tmp_path / "huge.spz")


def test_non_finite_value_is_refused_by_the_cli_with_no_file_left(tmp_path):
    g = _scene(200, seed=5)
    g.log_scales[37, 1] = float("nan")
    bad = g.to_store(tmp_path / "bad.zarr")
    with pytest.raises(UserInputError, match="log_scales of Gaussian 37 is not finite"):
        export_spz(bad, tmp_path / "api.spz")
    res = CliRunner().invoke(app, ["export", bad.path, "--spz", str(tmp_path / "cli.spz")])
    assert res.exit_code == 1, res.output
    assert "log_scales of Gaussian 37 is not finite" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "cli.spz").exists() and not list(tmp_path.glob(".cli.spz*"))  # nor a hidden partial one


def test_cli_export_spz(store, tmp_path):
    out = tmp_path / "cli.spz"
    res = CliRunner().invoke(app, ["export", store.path, "--spz", str(out), "--ply", str(tmp_path / "s.ply")])
    assert res.exit_code == 0, res.output
    assert f"wrote {store.n} Gaussians to {out} (version 3, SH degree 3, 12 fractional bits)" in res.output
    export_spz(store, tmp_path / "api.spz")
    assert out.read_bytes() == (tmp_path / "api.spz").read_bytes()  # gzip without a time stamp: reproducible
    assert out.stat().st_size < 0.3 * (tmp_path / "s.ply").stat().st_size
    res = CliRunner().invoke(app, ["export", store.path, "--spz", str(out), "--spz-version", "2"])
    assert res.exit_code != 0 and "already exists" in res.output
    res = CliRunner().invoke(app, ["export", store.path, "--spz", str(out), "--spz-version", "2", "--overwrite"])
    assert res.exit_code == 0 and read_spz(out).version == 2


@pytest.mark.parametrize("damage, message", [
    (lambda b: b[: len(b) // 2], "not a readable gzip stream"),
    (lambda b: gzip.compress(gzip.decompress(b)[:-100]), "truncated in its sh"),
    (lambda b: gzip.compress(b"XXXX" + gzip.decompress(b)[4:]), "not a .spz file"),
    (lambda b: gzip.compress(gzip.decompress(b)[:4] + struct.pack("<I", 9) + gzip.decompress(b)[8:]), "spz version 9"),
    (lambda b: b"ply\n" + b, "not a .spz file"),
])
def test_reader_names_the_file_of_a_bad_spz(store, tmp_path, damage, message):
    good = tmp_path / "good.spz"
    export_spz(store, good)
    bad = tmp_path / "bad.spz"
    bad.write_bytes(damage(good.read_bytes()))
    with pytest.raises(UserInputError, match=f"bad.spz: {message}"):
        read_spz(bad)


# ----------------------------------------------------------------------------- the export_spz stage


def test_pipeline_publishes_a_spz_per_style(tmp_path):
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.execute import run_pipeline

    pipeline = export_project(tmp_path, 700, "{name: spz, uses: export_spz, partition: style, inputs: {store: scene.store}}",
                          "outputs/scene_{style}.spz: spz.scene.spz")
    result = run_pipeline(load_pipeline(pipeline))
    assert result.ok, result.statuses
    for style in ("red", "blue"):
        published = tmp_path / "outputs" / f"scene_{style}.spz"
        assert published.is_symlink()
        stores = list((tmp_path / "ws" / "artifacts" / "scene").glob(f"*style={style}*/*/store"))
        assert len(stores) == 1, stores
        back = read_spz(published)
        assert back.n == 700 and back.sh_degree == 3
        assert_within_quantisation(back.fields, GaussianStore.open(stores[0]).read(), back.fractional_bits, 3)
    again = run_pipeline(load_pipeline(pipeline))
    assert not again.ids("executed")  # cached: nothing is written twice


# ----------------------------------------------------------------------------- splat-transform (npm)


@pytest.mark.parametrize("version", [2, 3])
def test_splat_transform_reads_our_spz(store, tmp_path, splat_transform, version):
    """Our .spz converted to .ply by splat-transform (Niantic's decoder in
    WebAssembly, back to the .ply frame) is the store within quantisation,
    and is what our own reader decodes."""
    spz, ply = tmp_path / "ours.spz", tmp_path / "back.ply"
    export_spz(store, spz, version=version)
    _convert(splat_transform, spz, ply)
    theirs = _ply_fields(ply)
    assert_within_quantisation(theirs, store.read(), 12, version)
    ours = read_spz(spz).fields
    for name in ("means", "log_scales", "sh_dc", "sh_rest"):
        assert np.abs(theirs[name] - ours[name]).max() <= 1e-5, name
    # alphas of 0 and 255 are infinite logits to Niantic's decoder, half a step inside to ours
    inside = np.abs(ours["opacity_logits"]) < 6.0
    assert np.abs(_sigmoid(theirs["opacity_logits"]) - _sigmoid(ours["opacity_logits"]))[inside].max() <= 1e-5
    assert 1.0 - np.abs((_unit(theirs["quats"]) * _unit(ours["quats"])).sum(axis=1)).min() <= 1e-6


@pytest.mark.parametrize("version", [3, 4])
def test_our_reader_reads_splat_transforms_spz(store, tmp_path, splat_transform, version):
    """splat-transform's .spz of our .ply (its writer, its conventions) read
    by our reader is the store within quantisation; for version 3 its bytes
    are ours: the same header and, past gzip, the same payload."""
    ply, theirs = tmp_path / "scene.ply", tmp_path / "theirs.spz"
    export_ply(store, ply)
    _convert(splat_transform, ply, theirs, "--spz-version", str(version))
    back = read_spz(theirs)
    assert (back.version, back.n, back.sh_degree) == (version, store.n, 3)
    # row 0's zero quaternion is no rotation at all: what a writer makes of it is its own choice
    keep = lambda fields: {k: v[1:] for k, v in fields.items()}  # noqa: E731
    assert_within_quantisation(keep(back.fields), keep(store.read()), back.fractional_bits, version)
    if version == 3:
        ours = tmp_path / "ours.spz"
        export_spz(store, ours, fractional_bits=back.fractional_bits)
        a = np.frombuffer(gzip.decompress(ours.read_bytes()), np.uint8)
        b = np.frombuffer(gzip.decompress(theirs.read_bytes()), np.uint8)
        assert a.shape == b.shape and bytes(a[:16]) == bytes(b[:16])
        rotations = 16 + store.n * (9 + 1 + 3 + 3)
        a, b = np.delete(a, np.s_[rotations:rotations + 4]), np.delete(b, np.s_[rotations:rotations + 4])
        diff = a.astype(int) - b.astype(int)
        # float32 against float64 arithmetic may put a value on the other side of a tie
        assert np.abs(diff).max() <= 1 and np.count_nonzero(diff) <= a.size // 1000


def test_our_reader_reads_a_degree_0_version_4_file(tmp_path, splat_transform):
    """Version 4 leaves out the empty SH stream of a degree-0 scene."""
    dc_only = _scene(400, degree=0, seed=6).to_store(tmp_path / "dc.zarr")
    export_ply(dc_only, tmp_path / "dc.ply")
    _convert(splat_transform, tmp_path / "dc.ply", tmp_path / "dc.spz")
    back = read_spz(tmp_path / "dc.spz")
    assert (back.version, back.n, back.sh_degree) == (4, 400, 0)
    keep = lambda fields: {k: v[1:] for k, v in fields.items()}  # noqa: E731  (row 0: the zero quaternion)
    assert_within_quantisation(keep(back.fields), keep(dc_only.read()), back.fractional_bits, 4)
