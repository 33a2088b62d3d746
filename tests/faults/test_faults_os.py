"""Operating-system faults reach the user as one line naming the path and the
cause (read-only file system, permission denied, no space left on device),
never as a traceback; a full disk during a checkpoint says so and leaves no
partial file. Read-only and full disks are real small tmpfs mounts (we run
as root, so chmod would not stop a write); tests skip where mount fails."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fpgs_flow.os_failures import (
    WorkspaceNotWritable,
    describe_error,
    torch_save,
    with_path,
)
from support.engine_pipelines import make_pipeline
from support.os_faults import _cli, _fill, _mount, _one_error_line, _store, _umount

# -------------------------------------------------------------- tmpfs mounts




def _read_only(folder: Path) -> None:
    r = subprocess.run(["mount", "-o", "remount,ro", str(folder)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot remount a tmpfs read-only: {r.stderr.strip()}")












# ------------------------------------------------------------ the wording
@pytest.mark.parametrize("code, words", [
    (errno.EROFS, "read-only file system: /x/y"),
    (errno.EACCES, "permission denied: /x/y"),
    (errno.EPERM, "permission denied: /x/y"),
    (errno.ENOSPC, "no space left on device while writing /x/y"),
    (errno.EDQUOT, "no space left on device while writing /x/y"),
    (errno.EISDIR, "is a directory: /x/y"),
])
def test_os_errors_in_plain_words(code, words):
    assert describe_error(OSError(code, os.strerror(code), "/x/y")) == words


def test_other_errors_keep_their_message():
    missing = FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), "/x/y")
    assert describe_error(missing) == f"FileNotFoundError: {missing}"
    assert describe_error(ValueError("bad")) == "ValueError: bad"
    ws = WorkspaceNotWritable("/w", OSError(errno.EROFS, os.strerror(errno.EROFS), "/w"))
    assert describe_error(ws) == "cannot write the workspace /w: read-only file system"
    # symlink / rename fail on their destination: that is the path named
    link = OSError(errno.EROFS, os.strerror(errno.EROFS), "../target", None, "/dest/link")
    assert describe_error(link) == "read-only file system: /dest/link"


def test_write_error_without_a_file_name_gets_one():
    exc = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # what f.write raises
    assert describe_error(with_path(exc, "/ws/a")) == "no space left on device while writing /ws/a"
    named = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/kept")
    assert with_path(named, "/other").filename == "/kept"


# ----------------------------------------------------------------- the CLI
def test_run_on_a_read_only_workspace(tmpfs):
    folder = tmpfs("ro")
    path = make_pipeline(folder)
    _read_only(folder)
    out = _cli("run", str(path), "--no-progress")
    _one_error_line(out, f"cannot write the workspace {folder / 'ws'}: read-only file system")
    assert out.returncode == 2


def test_run_whose_workspace_disk_is_full(tmpfs):
    folder = tmpfs("full", "64k")
    path = make_pipeline(folder)
    _fill(folder)
    out = _cli("run", str(path), "--no-progress")
    _one_error_line(out, f"cannot write the workspace {folder / 'ws'}: no space left on device")


def test_run_after_a_full_disk_adopts_the_workspace_it_began(tmpfs):
    """The failed run made the folder and its lock file; once there is space
    the next run takes that folder as its own (it is not a user's folder)."""
    from fpgs_flow.engine.lock import has_workspace_marker

    folder = tmpfs("full", "2m")  # room for the whole run once the filler is gone
    path = make_pipeline(folder)
    _fill(folder)
    assert _cli("run", str(path), "--no-progress").returncode == 2
    assert (folder / "ws").is_dir() and any((folder / "ws").iterdir())  # what the failed run left
    (folder / "filler").unlink()
    out = _cli("run", str(path), "--no-progress")
    assert out.returncode == 0, out.stderr
    assert has_workspace_marker(folder / "ws")


def test_marker_that_cannot_be_written_leaves_no_temporary(tmp_path, monkeypatch):
    import fpgs_flow.engine.lock as lock

    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), src, None, dst)

    monkeypatch.setattr(lock.os, "replace", full)
    with pytest.raises(WorkspaceNotWritable) as info:
        lock.mark_workspace(tmp_path)
    assert describe_error(info.value) == f"cannot write the workspace {tmp_path}: no space left on device"
    assert os.listdir(tmp_path) == []


PLUGIN = '''\
from fpgs_flow.engine import StageContext, StageParams, stage
from fpgs_flow.os_failures import torch_save


class Params(StageParams):
    target: str


@stage("t_checkpoint", version="1", params=Params, outputs=["done.txt"])
def t_checkpoint(ctx: StageContext) -> None:
    """Writes a 1 MB checkpoint to ``target``."""
    import torch

    torch_save({"w": torch.zeros(256 * 1024)}, ctx.params.target)
    ctx.output("done.txt").write_text("ok")
'''


def test_task_failing_on_a_full_disk_says_so(tmp_path, tmpfs):
    full = tmpfs("full", "64k")
    _fill(full)
    (tmp_path / "ckpt_stages.py").write_text(PLUGIN)
    (tmp_path / "pipeline.yaml").write_text(textwrap.dedent(f"""\
        workspace: ws
        plugins: [ckpt_stages]
        stages:
          - name: train
            uses: t_checkpoint
            params: {{target: {full / 'ckpt.pt'}}}
        """))
    out = _cli("run", str(tmp_path / "pipeline.yaml"), "--no-progress")
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr
    assert f"failed train[_]: no space left on device while writing {full / 'ckpt.pt'}" in out.stderr, out.stderr
    assert not (full / "ckpt.pt").exists()


def test_failed_publish_is_one_line(tmp_path, tmpfs):
    path = make_pipeline(tmp_path)
    with open(path, "a") as f:
        f.write("publish:\n  out/total.json: merge.total.json\n")
    dest = tmpfs("out")
    _read_only(dest)
    out = _cli("run", str(path), "--no-progress")
    # the destination the user wrote, not the hidden temporary link beside it
    line = _one_error_line(out, f"read-only file system: {dest / 'total.json'}", after_tasks=True)
    assert ".link-" not in line and line.endswith(str(dest / "total.json")), line
    assert out.returncode == 2, line


def test_failed_publish_leaves_no_temporary_link(tmp_path, monkeypatch):
    """The link is made beside the destination, then swapped in: when the swap
    fails, the temporary is removed and the error names the destination."""
    import fpgs_flow.engine.publish as execute  # publishing moved out of engine.execute

    def full(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), src, None, dst)

    monkeypatch.setattr(execute.os, "replace", full)
    dest = tmp_path / "total.json"
    with pytest.raises(OSError) as info:
        execute._link("ws/artifacts/x/total.json", dest)
    assert describe_error(info.value) == f"no space left on device while writing {dest}"
    assert os.listdir(tmp_path) == []


def test_export_to_a_read_only_place(tmp_path, tmpfs):
    store, _ = _store(tmp_path, 50)
    ro = tmpfs("ro")
    _read_only(ro)
    out = _cli("export", str(store), "--ply", str(ro / "x.ply"))
    _one_error_line(out, f"read-only file system: {ro / 'x.ply'}")


def test_import_ply_onto_a_full_disk(tmp_path, tmpfs):
    _, ply = _store(tmp_path)
    full = tmpfs("full", "64k")
    out = _cli("import-ply", str(ply), "--out", str(full / "store"))
    _one_error_line(out, "no space left on device while writing ", str(full))


def test_verbose_still_shows_the_traceback(tmp_path, tmpfs):
    store, _ = _store(tmp_path, 50)
    ro = tmpfs("ro")
    _read_only(ro)
    out = _cli("export", str(store), "--ply", str(ro / "x.ply"), FPGS_FLOW_VERBOSE="1")
    assert out.returncode != 0
    assert "Traceback" in out.stderr and out.stderr.rstrip().splitlines()[-1].startswith("error: read-only")


# ------------------------------------------------------------- checkpoints
def test_torch_save_on_a_full_disk_is_enospc_without_a_partial_file(tmpfs):
    import torch

    full = tmpfs("full", "64k")
    target = full / "ckpt.pt"
    with pytest.raises(OSError) as info:
        torch_save({"w": torch.zeros(256 * 1024)}, target)
    assert info.value.errno == errno.ENOSPC
    assert describe_error(info.value) == f"no space left on device while writing {target}"
    assert not target.exists()


def test_torch_save_into_a_read_only_folder_is_erofs(tmpfs):
    import torch

    ro = tmpfs("ro")
    _read_only(ro)
    with pytest.raises(OSError) as info:
        torch_save({"w": torch.zeros(4)}, ro / "a.pt")
    assert describe_error(info.value) == f"read-only file system: {ro / 'a.pt'}"


def test_checkpoint_on_a_full_disk_leaves_no_state_to_resume(tmpfs):
    import torch

    from fpgs_flow.gaussians.synthetic import random_gaussians
    from fpgs_flow.recon.trainer import (
        GaussianModel,
        TrainConfig,
        save_checkpoint,
        state_path_for,
    )

    disk = tmpfs("ckpt", "1m")
    model = GaussianModel(random_gaussians(1000, sh_degree=1, seed=0), TrainConfig(sh_degree=1), 1.0)
    gen = torch.Generator().manual_seed(0)
    path = disk / "ckpt"
    save_checkpoint(model, path, 10, gen, list(range(4)), complete=False)
    state = state_path_for(path)
    assert state.is_file()
    _fill(disk)
    # the store is rewritten in the space of the old one; the state then finds the disk full
    with pytest.raises(OSError) as info:
        save_checkpoint(model, path, 20, gen, list(range(4)), complete=False)
    assert info.value.errno == errno.ENOSPC
    assert describe_error(info.value) == f"no space left on device while writing {state.with_suffix('.tmp')}"
    assert not state.exists() and not state.with_suffix(".tmp").exists()


# ------------------------------------------------ zero tracebacks, any input
# Each case: command-line arguments, formatted with the ``places`` below
# ({tmp}, {store}, {ply}, {bad_pipeline}, {ro}, {full}). Add a case here when
# you find an input that printed a traceback.
BAD_INPUTS = [
    ["run", "{tmp}/nope.yaml"],
    ["run", "{bad_pipeline}"],
    ["status", "{tmp}/nope.yaml"],
    ["plan", "{bad_pipeline}"],
    ["import-ply", "{tmp}/nope.ply", "--out", "{tmp}/x"],
    ["import-ply", "{tmp}/junk.ply", "--out", "{tmp}/x"],
    ["import-ply", "{ply}", "--out", "{full}/store"],
    ["export", "{store}"],
    ["export", "{tmp}/no-store", "--ply", "{tmp}/x.ply"],
    ["export", "{store}", "--ply", "{ro}/x.ply"],
    ["export", "{store}", "--splat", "{ro}/x.splat"],
    ["ingest", "colmap", "{tmp}/no-root", "--out", "{tmp}/m1"],
    ["ingest", "nerfstudio", "{tmp}", "--out", "{tmp}/m2"],
    ["ingest", "colmap", "{tmp}", "--out", "{tmp}/m3", "--undistort", "bogus"],
    ["features-info", "{tmp}/nope"],
    ["render", "--scene", "{store}", "--manifest", "{tmp}/no-manifest", "--out", "{tmp}/r"],
    ["stylize", "--scene", "{store}", "--style", "{tmp}/s.png", "--out", "{tmp}/o", "--semantic", "maybe"],
    ["synth", "city", "--size", "tiny", "--out", "{ro}/city"],
]


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad")
    store, ply = _store(tmp)
    (tmp / "junk.ply").write_bytes(b"hello")
    bad = tmp / "bad" / "pipeline.yaml"
    make_pipeline(bad.parent)
    bad.write_text(bad.read_text().replace("{blocks: 3}", "{blocks: many}"))
    ro, full = tmp / "ro", tmp / "full"
    _mount(ro, "1m")
    _mount(full, "64k")
    try:
        _read_only(ro)
        yield {"tmp": tmp, "store": store, "ply": ply, "bad_pipeline": bad, "ro": ro, "full": full}
    finally:
        _umount(ro)
        _umount(full)


@pytest.mark.parametrize("args", BAD_INPUTS, ids=lambda a: " ".join(a))
def test_no_traceback_without_verbose(args, places, monkeypatch, capsys):
    """In this process through ``main()`` (as the console script), so the
    last-resort handler counts too; an exception escaping it is a failure."""
    from fpgs_flow.cli import main

    monkeypatch.delenv("FPGS_FLOW_VERBOSE", raising=False)
    monkeypatch.setattr(sys, "argv", ["fpgs-flow", *(a.format(**places) for a in args)])
    with pytest.raises(SystemExit) as info:
        main()
    err = capsys.readouterr().err
    assert info.value.code not in (0, None), err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("error: "), err


def _main(argv: list[str], monkeypatch) -> None:
    from fpgs_flow.cli import main

    monkeypatch.delenv("FPGS_FLOW_VERBOSE", raising=False)
    monkeypatch.setattr(sys, "argv", ["fpgs-flow", *argv])
    main()


def test_an_os_error_escaping_a_command_is_one_line(monkeypatch, capsys):
    import fpgs_flow.engine.discovery as discovery

    def unreadable(*a, **k):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), "/plugins/x.py")

    monkeypatch.setattr(discovery, "load_stage_types", unreadable)  # `stages` has no boundary of its own
    with pytest.raises(SystemExit) as info:
        _main(["stages"], monkeypatch)
    assert info.value.code == 2
    assert capsys.readouterr().err == "error: permission denied: /plugins/x.py\n"


def test_a_bug_keeps_its_traceback(monkeypatch):
    import fpgs_flow.engine.discovery as discovery

    def bug(*a, **k):
        raise RuntimeError("a bug in fpgs-flow")

    monkeypatch.setattr(discovery, "load_stage_types", bug)
    with pytest.raises(RuntimeError, match="a bug in fpgs-flow"):  # not swallowed: Python prints it
        _main(["stages"], monkeypatch)
