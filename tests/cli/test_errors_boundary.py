"""The CLI boundary catches the project's own error types (fpgs_flow.errors)
and OSError: a UserInputError is one line, a library bug (a KeyError or
ValueError from a lookup) keeps its traceback. Plus the blocks reader the
reconstruct stage uses."""

from __future__ import annotations

import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fpgs_flow.errors import FpgsFlowError, UnknownNameError, UserInputError
from support.engine_pipelines import make_pipeline


def _main(argv: list[str], monkeypatch) -> None:
    from fpgs_flow.cli import main

    monkeypatch.delenv("FPGS_FLOW_VERBOSE", raising=False)
    monkeypatch.setattr(sys, "argv", ["fpgs-flow", *argv])
    main()


def _raise(exc: BaseException):
    def boom(*a, **k):
        raise exc

    return boom


# ---------------------------------------------------------------- the hierarchy


def test_project_errors_share_one_base_and_keep_their_old_bases():
    from fpgs_flow.engine.config import PipelineError
    from fpgs_flow.engine.lock import WorkspaceLocked
    from fpgs_flow.engine.stage import StageError

    for kind in (PipelineError, StageError, WorkspaceLocked, UserInputError, UnknownNameError):
        assert issubclass(kind, FpgsFlowError), kind
    assert issubclass(PipelineError, ValueError) and issubclass(UserInputError, ValueError)
    assert issubclass(StageError, RuntimeError) and issubclass(WorkspaceLocked, RuntimeError)
    assert issubclass(UnknownNameError, KeyError)
    assert str(UnknownNameError("frame 'x' is not in m")) == "frame 'x' is not in m"  # not quoted like a KeyError


def test_bad_user_input_raises_user_input_error(tmp_path):
    from fpgs_flow.engine.execute import check_run_options
    from fpgs_flow.gaussians.ply import import_ply
    from fpgs_flow.gaussians.store import GaussianStore

    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"hello")
    with pytest.raises(UserInputError, match="junk.ply"):
        import_ply(junk, tmp_path / "store")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserInputError, match="empty"):
        GaussianStore.open(tmp_path / "empty")
    with pytest.raises(UserInputError, match="--workers"):
        check_run_options(-1, None)


# ---------------------------------------------------------------- the boundary


def test_a_user_input_error_is_one_line(monkeypatch, capsys, tmp_path):
    import fpgs_flow.gaussians.ply as ply

    monkeypatch.setattr(ply, "import_ply", _raise(UserInputError(f"{tmp_path}/x.ply: no end_header")))
    with pytest.raises(SystemExit) as info:
        _main(["import-ply", str(tmp_path / "x.ply"), "--out", str(tmp_path / "store")], monkeypatch)
    assert info.value.code == 1
    assert capsys.readouterr().err == f"error: {tmp_path}/x.ply: no end_header\n"


@pytest.mark.parametrize("bug", [KeyError("sh_rest"), ValueError("operands could not be broadcast")])
def test_a_library_bug_keeps_its_traceback(bug, monkeypatch, tmp_path):
    import fpgs_flow.gaussians.ply as ply

    monkeypatch.setattr(ply, "import_ply", _raise(bug))
    with pytest.raises(type(bug)) as info:  # not swallowed into "error: ...": Python prints the traceback
        _main(["import-ply", str(tmp_path / "x.ply"), "--out", str(tmp_path / "store")], monkeypatch)
    assert info.value is bug


def test_guarded_commands_show_a_bug_and_one_line_for_a_user_error(monkeypatch, capsys, tmp_path):
    import fpgs_flow.engine.workspace_contents as status

    path = make_pipeline(tmp_path / "proj")
    monkeypatch.setattr(status, "pipeline_status", _raise(KeyError("block")))
    with pytest.raises(KeyError):
        _main(["status", str(path)], monkeypatch)
    monkeypatch.setattr(status, "pipeline_status", _raise(UnknownNameError("stage 'x' is not in the pipeline")))
    with pytest.raises(SystemExit) as info:
        _main(["status", str(path)], monkeypatch)
    assert info.value.code == 2
    assert capsys.readouterr().err == "error: stage 'x' is not in the pipeline\n"


def test_a_project_error_escaping_a_command_is_one_line(monkeypatch, capsys):
    import fpgs_flow.engine.discovery as discovery
    from fpgs_flow.engine.stage import StageError

    monkeypatch.setattr(discovery, "load_stage_types", _raise(StageError("plugin x: stage 'y' is registered twice")))
    with pytest.raises(SystemExit) as info:  # `stages` has no boundary of its own: main's last resort
        _main(["stages"], monkeypatch)
    assert info.value.code == 2
    assert capsys.readouterr().err == "error: plugin x: stage 'y' is registered twice\n"


def test_a_bad_time_is_a_user_error():
    from fpgs_flow.cli.gaussians import _seconds

    assert _seconds(" 1.25") == 1.25
    with pytest.raises(UserInputError, match="--times: 'soon' is not a time in seconds"):
        _seconds("soon")


def test_a_file_torch_cannot_read_is_a_user_error(tmp_path):
    from fpgs_flow.semantics.autoencoder import load_autoencoder

    junk = tmp_path / "ae.pt"
    for data in (b"hello", b""):
        junk.write_bytes(data)
        with pytest.raises(UserInputError, match="ae.pt: not a readable torch file"):
            load_autoencoder(junk)


def test_verbose_adds_the_traceback_to_a_user_error(monkeypatch, capsys, tmp_path):
    import fpgs_flow.engine.workspace_contents as status

    path = make_pipeline(tmp_path / "proj")
    monkeypatch.setattr(status, "pipeline_status", _raise(UserInputError("bad value")))
    with pytest.raises(SystemExit):
        _main(["status", str(path), "--verbose"], monkeypatch)
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == "error: bad value"


# ---------------------------------------------------------------- the blocks reader


def _blocks(folder: Path, **columns) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), folder / "blocks.parquet")
    return folder


def test_read_block_cameras(tmp_path):
    from fpgs_flow.blocks.manifest import read_block_cameras

    folder = _blocks(tmp_path / "b", block_id=["b000", "b001"], frame_ids=[["v1", "v2"], ["v3"]],
                     bounds=[[0, 0, 0, 1, 1, 1], None])
    for where in (folder, folder / "blocks.parquet"):  # the folder or the file
        table = read_block_cameras(where)
        assert table.block("b000").frame_ids == ["v1", "v2"] and table.block("b000").bounds == [0, 0, 0, 1, 1, 1]
        assert table.block("b001").bounds is None and table.all_bounds() == [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]
    with pytest.raises(UnknownNameError, match=r"blocks.parquet: no block 'b009'"):
        table.block("b009")
    with pytest.raises(FileNotFoundError, match="blocks.parquet not found"):
        read_block_cameras(tmp_path / "nowhere")
    with pytest.raises(UserInputError, match="missing column 'frame_ids'"):
        read_block_cameras(_blocks(tmp_path / "c", block_id=["b000"]))
    with pytest.raises(UserInputError, match="bounds must have 6 values, got 2"):
        read_block_cameras(_blocks(tmp_path / "d", block_id=["b0"], frame_ids=[["v"]], bounds=[[0.0, 1.0]]))


def test_reconstruct_reports_a_bad_blocks_input_as_a_stage_error(tmp_path):
    import stages.reconstruct as rs
    from fpgs_flow.engine import StageContext, StageError
    from fpgs_flow.recon.toy import write_toy_manifest

    manifest = write_toy_manifest(tmp_path / "toy", n_views=4, width=16, height=12, n_points=20)
    p = rs.ReconstructParams(iterations=1, checkpoint_every=0)
    bad = _blocks(tmp_path / "b", block_id=["b000"])
    ctx = StageContext(stage_name="reconstruct", params=p, inputs={"manifest": manifest, "blocks": bad},
                       out_dir=tmp_path / "out", partition={"block": "b000"})
    with pytest.raises(StageError, match="missing column 'frame_ids'"):
        rs.reconstruct(ctx)


def test_evaluate_without_views():
    import math

    import torch

    from fpgs_flow.recon.init import gaussians_from_points
    from fpgs_flow.recon.trainer import evaluate

    g = gaussians_from_points(torch.zeros(1, 3).numpy(), torch.zeros(1, 3, dtype=torch.uint8).numpy(), sh_degree=0)
    ev = evaluate(g, [])
    assert math.isnan(ev["psnr"]) and ev["psnr_per_view"] == []
