"""benchmarks/bench_scale.py's own logic on tiny inputs: the view series'
options, the view subsets it writes, the scene count and the exponent fit."""

from __future__ import annotations

import pytest

from support.script_modules import load_script


def _bench():
    return load_script("benchmarks/bench_scale.py")


def test_view_counts_take_numbers_and_all():
    b = _bench()
    assert b.view_counts(None) == [None]
    assert b.view_counts("150, 300,all") == [150, 300, None]
    with pytest.raises(ValueError, match="'-3' is not a positive view count"):
        b.view_counts("150,-3")


def test_view_subsets_keep_whole_runs_of_eight_and_every_test_view(tiny_city, tmp_path):
    import pycolmap

    b = _bench()
    total = len(pycolmap.Reconstruction(str(tiny_city / "sparse" / "0")).images)
    assert b.view_subset(tiny_city, None, tmp_path) == (tiny_city, total)
    assert total >= 16
    root, n = b.view_subset(tiny_city, 8, tmp_path)
    names = sorted(im.name for im in pycolmap.Reconstruction(str(root / "sparse" / "0")).images.values())
    assert n == len(names) == 8 and root != tiny_city
    all_names = sorted(im.name for im in pycolmap.Reconstruction(str(tiny_city / "sparse" / "0")).images.values())
    kept = [all_names.index(x) for x in names]
    assert kept == list(range(kept[0], kept[0] + 8)) and kept[0] % 8 == 0  # a whole run, from its test view
    assert (root / "images").resolve() == (tiny_city / "images").resolve()


def test_scene_count_from_the_ply_header(tmp_path):
    b = _bench()
    ply = tmp_path / "s.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1234\nproperty float x\nend_header\n")
    assert b.ply_count(ply) == 1234
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nend_header\n")
    with pytest.raises(ValueError, match="bad.ply: no 'element vertex'"):
        b.ply_count(bad)


def test_exponent_fit_recovers_a_power_law():
    b = _bench()
    xs = [150, 300, 624]
    assert b.fit_exponent(xs, [2.0 * x**0.9 for x in xs]) == pytest.approx(0.9, abs=1e-3)
    assert b.fit_exponent([150], [3.0]) is None


def test_a_view_series_refuses_several_counts(tmp_path):
    b = _bench()
    with pytest.raises(SystemExit):
        b.main(["--views", "150,300", "--gaussians", "1e5,1e6", "--data", str(tmp_path), "--size", "tiny"])
    with pytest.raises(SystemExit):
        b.main(["--scene", str(tmp_path / "x.ply"), "--gaussians", "1e5", "--data", str(tmp_path)])
    assert not any(tmp_path.iterdir())  # refused before anything was made
