"""INRIA .ply import/export, .splat export, CLI commands."""

import numpy as np
import pytest
from plyfile import PlyData, PlyElement
from typer.testing import CliRunner

from fpgs_flow.cli.app import app
from fpgs_flow.gaussians.ply import (
    export_ply,
    export_ply_from_template,
    export_splat,
    import_ply,
    ply_property_names,
)
from fpgs_flow.gaussians.store import GaussianStore
from fpgs_flow.gaussians.synthetic import random_gaussians


@pytest.mark.parametrize("deg", [0, 1, 2, 3])
@pytest.mark.parametrize("normals", [True, False])
def test_round_trip_exact(tmp_path, deg, normals):
    g = random_gaussians(777, sh_degree=deg, seed=deg)
    src = g.to_store(tmp_path / "src", chunk_rows=100)
    export_ply(src, tmp_path / "a.ply", normals=normals, rows=256)
    back = import_ply(tmp_path / "a.ply", tmp_path / "back", rows=200)
    assert back.n == 777 and back.sh_degree == deg
    for f in ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest"):
        np.testing.assert_array_equal(back.read([f])[f], src.read([f])[f])
    # A second export is byte-identical.
    export_ply(back, tmp_path / "b.ply", normals=normals)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()


@pytest.mark.parametrize("normals", [True, False])
@pytest.mark.parametrize("zero_rest", [False, True])
def test_template_ply_equals_a_fresh_export_when_only_colours_change(tmp_path, normals, zero_rest):
    g = random_gaussians(1000, sh_degree=3, seed=1)
    src = g.to_store(tmp_path / "src", chunk_rows=128)
    export_ply(src, tmp_path / "template.ply", normals=normals)
    new = src.copy_to(tmp_path / "new")
    new = GaussianStore.open(tmp_path / "new", "r+")
    rng = np.random.default_rng(0)
    new.write_rows(0, {"sh_dc": rng.normal(size=(1000, 3)).astype(np.float32)})
    if zero_rest:
        new.write_rows(0, {"sh_rest": np.zeros((1000, 15, 3), np.float32)})
    export_ply_from_template(tmp_path / "template.ply", new, tmp_path / "patched.ply", zero_sh_rest=zero_rest, rows=300)
    export_ply(new, tmp_path / "fresh.ply", normals=normals)
    assert (tmp_path / "patched.ply").read_bytes() == (tmp_path / "fresh.ply").read_bytes()


def test_template_of_another_scene_is_refused(tmp_path):
    a = random_gaussians(200, sh_degree=1, seed=1).to_store(tmp_path / "a")
    b = random_gaussians(200, sh_degree=1, seed=2).to_store(tmp_path / "b")
    c = random_gaussians(150, sh_degree=1, seed=1).to_store(tmp_path / "c")
    export_ply(a, tmp_path / "a.ply")
    with pytest.raises(ValueError, match="positions differ"):
        export_ply_from_template(tmp_path / "a.ply", b, tmp_path / "out.ply")
    with pytest.raises(ValueError, match="150"):
        export_ply_from_template(tmp_path / "a.ply", c, tmp_path / "out.ply")
    with pytest.raises(ValueError, match="SH degree 3"):
        export_ply_from_template(tmp_path / "a.ply", random_gaussians(200, sh_degree=3).to_store(tmp_path / "d"),
                                 tmp_path / "out.ply")


def test_plyfile_reads_inria_names_in_order(tmp_path):
    g = random_gaussians(20, sh_degree=3)
    export_ply(g.to_store(tmp_path / "s"), tmp_path / "x.ply")
    ply = PlyData.read(str(tmp_path / "x.ply"))
    names = [p.name for p in ply["vertex"].properties]
    expected = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)] \
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert names == expected == ply_property_names(3)
    assert all(p.val_dtype in ("f4", "float32") for p in ply["vertex"].properties)
    v = ply["vertex"].data
    # f_rest is channel-major: f_rest_{c*15 + k-1} = coefficient k of channel c.
    np.testing.assert_array_equal(v["f_rest_16"], g.sh[:, 2, 1].numpy())
    np.testing.assert_array_equal(v["f_rest_0"], g.sh[:, 1, 0].numpy())
    np.testing.assert_array_equal(v["opacity"], g.opacity_logits.numpy())
    assert np.all(v["nx"] == 0)


def test_import_by_name_any_order_and_types(tmp_path):
    # gsplat-style: no normals, a different property order, float64, extra property.
    n = 10
    rng = np.random.default_rng(1)
    names = ["rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "opacity", "f_dc_0", "f_dc_1", "f_dc_2",
             "scale_0", "scale_1", "scale_2", "extra"] + [f"f_rest_{i}" for i in range(9)]
    arr = np.zeros(n, dtype=[(nm, "f8") for nm in names])
    for nm in names:
        arr[nm] = rng.normal(size=n)
    PlyData([PlyElement.describe(arr, "vertex")], text=True).write(str(tmp_path / "g.ply"))
    s = import_ply(tmp_path / "g.ply", tmp_path / "s")
    assert s.sh_degree == 1
    np.testing.assert_array_equal(s.read(["quats"])["quats"][:, 2], arr["rot_2"].astype(np.float32))
    np.testing.assert_array_equal(s.read(["sh_rest"])["sh_rest"][:, 2, 1], arr["f_rest_5"].astype(np.float32))


def test_import_errors(tmp_path):
    arr = np.zeros(3, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(arr, "vertex")]).write(str(tmp_path / "pts.ply"))
    with pytest.raises(ValueError, match="missing vertex properties: f_dc_0"):
        import_ply(tmp_path / "pts.ply", tmp_path / "s")
    with pytest.raises(FileNotFoundError):
        import_ply(tmp_path / "none.ply", tmp_path / "s")
    (tmp_path / "junk.ply").write_bytes(b"hello")
    with pytest.raises(ValueError, match="not a readable"):
        import_ply(tmp_path / "junk.ply", tmp_path / "s")


def test_splat_export(tmp_path):
    g = random_gaussians(50, sh_degree=1)
    export_splat(g.to_store(tmp_path / "s"), tmp_path / "x.splat")
    raw = np.fromfile(tmp_path / "x.splat", dtype=[("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4),
                                                   ("rot", "u1", 4)])
    assert len(raw) == 50 and (tmp_path / "x.splat").stat().st_size == 50 * 32
    imp = raw["scale"].astype(np.float64).prod(1) * (raw["rgba"][:, 3] + 0.5) / 255
    assert np.all(np.diff(imp) <= 0.01 * imp.max())  # most important first (opacity quantised to 8 bits)
    pos = {tuple(p) for p in g.means.numpy().tolist()}
    assert all(tuple(p) in pos for p in raw["pos"].tolist())


def test_cli_import_export(tmp_path):
    g = random_gaussians(30, sh_degree=2)
    export_ply(g.to_store(tmp_path / "s"), tmp_path / "in.ply")
    runner = CliRunner()
    r = runner.invoke(app, ["import-ply", str(tmp_path / "in.ply"), "--out", str(tmp_path / "store")])
    assert r.exit_code == 0, r.output
    assert GaussianStore.open(tmp_path / "store").n == 30
    r = runner.invoke(app, ["export", str(tmp_path / "store"), "--ply", str(tmp_path / "out.ply"),
                            "--splat", str(tmp_path / "out.splat")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out.ply").read_bytes() == (tmp_path / "in.ply").read_bytes()
    assert (tmp_path / "out.splat").stat().st_size == 30 * 32
    r = runner.invoke(app, ["import-ply", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "not found" in r.output
