"""Every ``cameras`` knob (a dataset manifest's, the kitti360 reader's
options) reads the same spellings the same way: one schema per knob."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from fpgs_flow.data.dataset_spec import DatasetSpec
from fpgs_flow.data.kitti360 import Kitti360Options

SPELLINGS = [("00,01", ["00", "01"]), (" 1", ["01"]), ([0, 1], ["00", "01"]), (["00"], ["00"]), ("01, 00", ["01", "00"])]


@pytest.mark.parametrize("given, names", SPELLINGS)
def test_the_manifest_and_the_reader_read_cameras_alike(given, names):
    spec = DatasetSpec(name="d", reader="kitti360", root="r", cameras=given)
    assert list(spec.cameras) == names
    assert list(Kitti360Options(cameras=given).cameras) == names


@pytest.mark.parametrize("bad", ["4:2", "a:b", "12"])
def test_the_manifest_and_the_reader_refuse_the_same_frame_ranges(bad):
    with pytest.raises((ValidationError, ValueError)):
        DatasetSpec(name="d", reader="kitti360", root="r", frames=bad)
    with pytest.raises((ValidationError, ValueError)):
        Kitti360Options(frames=bad)
