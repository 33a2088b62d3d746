#!/usr/bin/env python
"""The hostile round: about 200 faults and hostile inputs, each run from
outside (``python -m fpgs_flow.cli ...`` as a subprocess, as a user would
type it) on a tiny pipeline of the project's own stages.

    python tools/hostile_round.py --scratch /tmp/round          # the whole round
    python tools/hostile_round.py --scratch /tmp/round --quick  # a subset for CI
    python tools/hostile_round.py --scratch /tmp/round --only kill,locks

Each case prints one JSON object (exit code, Python traceback or not,
error lines, wall and CPU seconds, what its follow-up checks found); the
last line is a summary. After a case, the workspace it touched must still
answer ``status``, must hold no task a finished run left ``running``, and a
``resume`` (once the user has undone the hostile edit) must end with every
task done. Its artifacts must equal a clean build's byte for byte under the
same key, and the user files planted beforehand must be intact. The exit
code is 1 when any count of the summary is non-zero (see
docs/reliability.md, "The hostile round").
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fpgs_flow.samples import city_pipelines as city

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "fpgs_flow.cli"]
SLOW_S = 2.0  # a hostile file must be answered within this many CPU seconds

MANIFEST = city.city_manifest(extra="references:\n  sunset: styles/sunset/images/*.png\n"
                                     "synthetic: {kind: city, size: tiny, seed: 0}\n")

# Cheap stages of every kind the issue names: generation (synth, from the
# manifest), ingest, blocks and their merge (the store and its .ply), a
# feature store and a style dictionary that reads the label maps.
PIPELINE = (city.pipeline_head() + city.block_stages("iterations: 5, densify_from: 100, sh_degree: 0, checkpoint_every: 0")
            + city.LABEL_FEATURES + city.stage("dictionary", "style_dictionary", partition="style", params="encoder: {name: labels}, clusters: 4")
            + "publish:\n  outputs/scene.ply: merge.scene.ply\nscheduler: {workers: 0, retries: 0}\n")
N_TASKS = 7  # ingest, partition, 2 blocks, merge, features, dictionary
# what each stage feeds, for a case that removes a stage's artifacts so a run executes it again
BELOW = {"ingest": ["partition", "reconstruct", "merge", "features"], "partition": ["reconstruct", "merge"],
         "reconstruct": ["merge"], "merge": [], "features": [], "dictionary": []}
TRACEBACK = re.compile(r"Traceback \(most recent call last\)|std::bad_alloc|Segmentation fault|core dumped")
ERROR_LINE = re.compile(r"^\s*(error\b|failed\s|stopped:|fatal\b)", re.I)
SUMMARY = re.compile(r"(\d+) executed, (\d+) cached, (\d+) failed, (\d+) skipped")
PLAN_LINE = re.compile(r"plan: (\d+) task\(s\) would run, (\d+) cached")

# ---------------------------------------------------------------------------
# running a command


@dataclass
class Call:
    args: list[str]
    rc: int
    out: str
    err: str
    wall: float
    cpu: float
    hang: bool

    @property
    def traceback(self) -> bool:
        return bool(TRACEBACK.search(self.err) or TRACEBACK.search(self.out))

    @property
    def crashed(self) -> bool:  # a signal the command did not get from us
        return self.rc < 0 and not self.hang

    def lines(self) -> list[str]:
        """The stderr lines a user reads as the answer (warnings aside)."""
        return [ln for ln in self.err.splitlines() if ln.strip() and not ln.lstrip().lower().startswith("warning")]

    def error_lines(self) -> list[str]:
        return [ln for ln in self.err.splitlines() if ERROR_LINE.match(ln)]

    def first(self) -> str:
        lines = self.error_lines() or self.lines()
        return (lines[0] if lines else "")[:300]

    def summary(self) -> tuple[int, int, int, int] | None:
        """The last run summary (a dataset recipe run prints its own first)."""
        found = SUMMARY.findall(self.err)
        return tuple(int(g) for g in found[-1]) if found else None  # type: ignore[return-value]


def task_lines(err: str, word: str) -> set[str]:
    """The tasks stderr says are ``word`` (``failed X: ...``, ``skipped X: ...``)."""
    return set(re.findall(rf"^\s*(?:{word})\s+(\S+?):", err, re.M))


def cmd_text(args: list[str]) -> str:
    shown = ["fpgs-flow" if a == "fpgs_flow.cli" else a for a in args]
    if shown[:3] == [sys.executable, "-m", "fpgs-flow"]:
        shown = shown[2:]
    return " ".join(a if re.fullmatch(r"[\w./:=,+@%-]+", a) else json.dumps(a) for a in shown)[:400]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


def run_cmd(args: list[str], cwd: Path, timeout: float, env: dict[str, str] | None = None) -> Call:
    """Run ``args`` in its own session; on timeout the whole group is
    killed (a hang). CPU seconds are the child's own (os.wait4), so a
    busy machine does not make a quick answer look slow."""
    with tempfile.TemporaryFile() as fo, tempfile.TemporaryFile() as fe:
        t0 = time.monotonic()
        proc = subprocess.Popen(args, cwd=cwd, stdout=fo, stderr=fe, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True)
        hang = False
        status, usage = 0, None
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - t0 > timeout:
                hang = True
                os.killpg(proc.pid, signal.SIGKILL)
                _, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.01)
        wall = time.monotonic() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here, not by Popen
        with contextlib.suppress(ProcessLookupError):  # what the command left running (dask workers...)
            os.killpg(proc.pid, signal.SIGKILL)
        fo.seek(0)
        fe.seek(0)
        out = fo.read().decode(errors="replace")
        err = fe.read().decode(errors="replace")
    cpu = usage.ru_utime + usage.ru_stime if usage else 0.0
    return Call(args, proc.returncode, out, err, wall, cpu, hang)


# ---------------------------------------------------------------------------
# files


def tree_digests(folder: Path) -> dict[str, str]:
    """sha256 of every file under an artifact folder but its _meta.json."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink() and p.name != "_meta.json":
            out[p.relative_to(folder).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def artifacts(project: Path) -> dict[tuple[str, str, str], Path]:
    """(stage, partition, key) -> folder, in the project's workspaces (its
    own and its dataset recipe's)."""
    found = {}
    for ws in [project / "ws", *project.glob(".fpgs-flow-samples/*/workspace")]:
        for meta in ws.glob("artifacts/*/*/*/_meta.json"):
            art = meta.parent
            found[(art.parent.parent.name, art.parent.name, art.name)] = art
    return found


def fingerprint(folder: Path, skip: Callable[[Path], bool] = lambda p: False) -> dict[str, tuple[int, int]]:
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            p = Path(dirpath, name)
            if skip(p):
                continue
            st = p.lstat()
            out[p.relative_to(folder).as_posix()] = (st.st_size, st.st_mtime_ns)
    return out


def same_size_edit(path: Path, offset: int, xor: int = 0x01) -> None:
    """Flip bits of one byte, keep the size, restore the mtime (``touch -r``)."""
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[offset % len(data)] ^= xor
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def ply_layout(path: Path) -> tuple[int, int, list[str]]:
    """(body offset, vertex count, float property names) of a binary .ply
    whose vertex properties are all float32 (what ``export --ply`` writes)."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    count = int(re.search(r"element vertex (\d+)", header).group(1))
    names = re.findall(r"property float (\S+)", header)
    return end, count, names


# ---------------------------------------------------------------------------
# the round


@dataclass
class Case:
    name: str
    cls: str
    fn: Callable[[Round, Case], None]
    quick: bool = False
    hostile_file: bool = False  # answered in < SLOW_S CPU seconds, in one line
    record: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    calls: list[Call] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.name = " ".join(self.name.split())  # one line in the listing and the records

    def problem(self, kind: str, detail: str) -> None:
        self.problems.append(f"{kind}: {detail[:400]}")


PROBLEM_KINDS = ("traceback", "crash", "hang", "unrecoverable", "stale", "deleted_user_file", "slow", "multi_line",
                 "running_left", "wrote_on_refusal", "expectation")


class Round:
    def __init__(self, scratch: Path, timeout: float, quick: bool, keep: bool, run_timeout: float = 300.0) -> None:
        self.scratch = scratch
        self.timeout = timeout
        self.run_timeout = run_timeout
        self.quick = quick
        self.keep = keep
        self.env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.env.pop("FPGS_FLOW_VERBOSE", None)  # the round is about what a user sees without --verbose
        self.ref: dict[tuple[str, str, str], dict[str, str]] = {}
        self.ref_b: dict[tuple[str, str, str], dict[str, str]] = {}
        self.irreproducible: set[tuple[str, str, str]] = set()
        self.counter = 0
        self._lock = threading.Lock()
        self._local = threading.local()

    # each worker thread runs one case at a time, with its own copy S of the clean build
    @property
    def case(self) -> Case | None:
        return getattr(self._local, "case", None)

    @case.setter
    def case(self, value: Case | None) -> None:
        self._local.case = value

    @property
    def mounts(self) -> list[Path]:
        if not hasattr(self._local, "mounts"):
            self._local.mounts = []
        return self._local.mounts

    @property
    def shared(self) -> Path:
        """This thread's copy of the clean build, where hostile files are planned."""
        if not hasattr(self._local, "shared"):
            with self._lock:
                self.counter += 1
                n = self.counter
            self._local.shared = self.scratch / f"S{n}"
            shutil.copytree(self.scratch / "A", self._local.shared, symlinks=True)
        return self._local.shared

    # -- commands ----------------------------------------------------------

    def fpgs(self, *args: str, cwd: Path, timeout: float | None = None, env: dict[str, str] | None = None,
             record: bool = True) -> Call:
        # a command that executes tasks may rebuild the whole tiny pipeline (about 100 s on 2 busy cores)
        limit = timeout or (self.run_timeout if args and args[0] in ("run", "resume") else self.timeout)
        call = run_cmd([*CLI, *args], cwd, limit, env or self.env)
        if self.case is not None and record:
            self.case.calls.append(call)
            if call.traceback:
                self.case.problem("traceback", f"{cmd_text(call.args)}: {call.err.strip().splitlines()[-1][:200]}")
            if call.crashed:
                self.case.problem("crash", f"{cmd_text(call.args)}: signal {-call.rc}")
            if call.hang:
                self.case.problem("hang", f"{cmd_text(call.args)}: still running after {limit:.0f} s")
        return call

    def background(self, *args: str, cwd: Path) -> subprocess.Popen:
        return subprocess.Popen([*CLI, *args], cwd=cwd, env=self.env, start_new_session=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    # -- projects ----------------------------------------------------------

    def template(self, folder: Path, pipeline: str = PIPELINE) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "city.yaml").write_text(MANIFEST)
        (folder / "pipeline.yaml").write_text(pipeline)
        return folder

    def fresh(self, name: str, source: Path | None = None) -> Path:
        """A copy of the clean build A (its workspace, dataset and recipe)."""
        with self._lock:
            self.counter += 1
            n = self.counter
        dest = self.scratch / "cases" / f"{n:03d}-{re.sub(r'[^A-Za-z0-9_.-]', '_', name)[:60]}"
        shutil.copytree(source or self.scratch / "A", dest, symlinks=True)
        self.case.record.setdefault("folders", []).append(str(dest))
        return dest

    def dataset(self, project: Path) -> Path:
        return (project / "ds").resolve()

    def plant(self, project: Path, rel: str, text: str = "the user's own file\n") -> tuple[Path, str]:
        p = project / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
        return p, hashlib.sha256(text.encode()).hexdigest()

    def check_planted(self, planted: list[tuple[Path, str]]) -> None:
        for p, digest in planted:
            if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != digest:
                self.case.problem("deleted_user_file", f"{p} was {'changed' if p.is_file() else 'deleted'}")

    @contextlib.contextmanager
    def tmpfs(self, folder: Path, size: str) -> Iterator[Path]:
        folder.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True,
                           text=True)
        if r.returncode != 0:
            raise Skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
        self.mounts.append(folder)
        try:
            yield folder
        finally:
            self.unmount(folder)

    def remount(self, folder: Path, options: str) -> None:
        r = subprocess.run(["mount", "-o", f"remount,{options}", str(folder)], capture_output=True, text=True)
        if r.returncode != 0:
            raise Skip(f"cannot remount {folder} {options}: {r.stderr.strip()}")

    def unmount(self, folder: Path) -> None:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)
        if folder in self.mounts:
            self.mounts.remove(folder)

    # -- checks --------------------------------------------------------------

    def stale(self, project: Path) -> list[str]:
        """Artifacts of ``project`` whose bytes differ from the clean build's
        under the same (stage, partition, key)."""
        bad = []
        for ident, art in artifacts(project).items():
            if ident not in self.ref:
                continue
            if tree_digests(art) != self.ref[ident]:
                if ident in self.irreproducible:
                    self.case.record.setdefault("irreproducible_rebuilt", []).append("/".join(ident))
                else:
                    bad.append(f"{'/'.join(ident)}")
        return bad

    def running_left(self, project: Path, workspace: str = "ws") -> list[str]:
        runs = sorted((project / workspace / "runs").glob("*.json"))
        if not runs:
            return []
        try:
            rec = json.loads(runs[-1].read_text())
        except (OSError, ValueError) as exc:
            return [f"{runs[-1].name}: unreadable ({exc})"]
        return [k for k, v in rec.get("tasks", {}).items() if isinstance(v, dict) and v.get("status") == "running"]

    def settle(self, project: Path, restore: Callable[[], None] | None = None, *, killed: bool = False,
               pipeline: str = "pipeline.yaml", verify: bool = False, workspace: str = "ws") -> None:
        """The follow-up a user makes after the case: status, resume (after
        undoing the hostile edit when resume refuses), and the checks."""
        case = self.case
        st = self.fpgs("status", pipeline, "--json", cwd=project)
        case.record["status_rc"] = st.rc
        if st.rc != 0 and len(st.lines()) != 1:
            case.problem("multi_line", f"status after the case: {len(st.lines())} lines: {st.first()}")
        if not killed:
            left = self.running_left(project, workspace)
            if left:
                case.problem("running_left", f"{len(left)} task(s) left running in the run record: {', '.join(left[:5])}")
        res = self.fpgs("resume", pipeline, "--no-progress", cwd=project)
        case.record["resume_rc"] = res.rc
        if res.rc != 0:
            case.record["resume_line"] = res.first()
            if len(res.error_lines()) > 1 and not res.summary():
                case.problem("multi_line", f"resume before the undo: {len(res.error_lines())} error lines")
            if restore is not None:
                restore()
            res = self.fpgs("resume", pipeline, "--no-progress", cwd=project)
            case.record["resume_after_undo_rc"] = res.rc
        summary = res.summary()
        if res.rc != 0 or (summary and (summary[2] or summary[3])):
            case.problem("unrecoverable", f"resume ends {res.rc}: {res.first() or res.err.strip()[-200:]}")
        elif summary and summary[0] + summary[1] != N_TASKS and pipeline == "pipeline.yaml":
            case.problem("unrecoverable", f"resume reached {summary[0] + summary[1]} of {N_TASKS} tasks")
        if verify:
            v = self.fpgs("verify", pipeline, cwd=project)
            case.record["verify_rc"] = v.rc
            if v.rc != 0:
                case.problem("stale", f"verify after resume exits {v.rc}: {v.first()}")
        bad = self.stale(project)
        if bad:
            case.problem("stale", f"{len(bad)} artifact(s) differ from the clean build under the same key: {', '.join(bad[:4])}")

    def one_line(self, call: Call, what: str = "") -> None:
        """A refusal is one line; a run that failed tasks says one `failed`
        line for each task its summary counts failed, and no other error."""
        if call.rc == 0 or call.hang:
            return
        summary = call.summary()
        if summary is not None:
            # a failure is said as it happens and again in the closing list: count tasks, not lines
            failed, skipped = task_lines(call.err, "failed"), task_lines(call.err, "skipped|not run")
            # beside the failed tasks, at most the one line that says why the run stopped
            others = [ln for ln in call.error_lines() if not re.match(r"\s*failed\s", ln)]
            if len(others) == 1 and re.match(r"\s*stopped:", others[0]):
                others = []
            if len(failed) != summary[2] or others or failed & skipped:
                self.case.problem("multi_line", f"{what or cmd_text(call.args)}: {len(failed)} tasks said failed for a "
                                  f"summary of {summary[2]} failed, {len(failed & skipped)} said failed and skipped, "
                                  f"{len(others)} other error lines: {others[:2]}")
            return
        errors = call.error_lines()
        if len(errors) > 1 or (not errors and len(call.lines()) != 1):
            shown = errors or call.lines()
            self.case.problem("multi_line", f"{what or cmd_text(call.args)}: {len(shown)} lines: "
                              f"{' | '.join(shown[:3])[:300]}")

    def expect(self, ok: bool, detail: str) -> None:
        if not ok:
            self.case.problem("expectation", detail)


class Skip(Exception):
    """A case this machine cannot run (no tmpfs, no chattr...)."""


CASES: list[Case] = []


def case(name: str, cls: str, *, quick: bool = False, hostile_file: bool = False):
    def add(fn: Callable[[Round, Case], None]) -> Callable[[Round, Case], None]:
        CASES.append(Case(name, cls, fn, quick=quick, hostile_file=hostile_file))
        return fn
    return add


# ---------------------------------------------------------------------------
# hostile pipeline files, answered by `plan` on a copy of the clean build


def hostile_file(r: Round, c: Case, text: str | bytes, must_refuse: bool = True, name: str = "hostile.yaml",
                 expect: str | None = None) -> None:
    """``plan`` on a hostile pipeline beside the shared project S: one line,
    quickly, writing nothing. A file plan accepts is then run on a private
    copy and settled."""
    shared = r.shared
    path = shared / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    before = fingerprint(shared, lambda p: p.name == name)
    call = r.fpgs("plan", name, cwd=shared)
    c.record.update(rc=call.rc, line=call.first(), cpu_s=round(call.cpu, 3))
    after = fingerprint(shared, lambda p: p.name == name)
    path.unlink(missing_ok=True)
    if before != after:
        changed = sorted(set(before.items()) ^ set(after.items()))
        c.problem("wrote_on_refusal" if call.rc else "expectation",
                  f"plan wrote into the project: {', '.join(sorted({k for k, _ in changed})[:4])}")
        shutil.rmtree(shared)
        shutil.copytree(r.scratch / "A", shared, symlinks=True)
    if call.cpu > SLOW_S:
        c.problem("slow", f"plan took {call.cpu:.2f} CPU s ({call.wall:.1f} s wall)")
    r.one_line(call, "plan")
    if expect and call.rc != 0 and expect not in call.err:
        c.problem("expectation", f"the refusal does not say {expect!r}: {call.first()}")
    if call.rc == 0:
        c.record["accepted"] = True
        if must_refuse:
            c.problem("expectation", "plan accepted it")
        proj = r.fresh(c.name)
        (proj / "pipeline.yaml").write_bytes(text if isinstance(text, bytes) else text.encode())
        planted = [r.plant(proj, "notes/mine.txt")]
        run = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
        c.record.update(run_rc=run.rc, run_line=run.first())
        r.one_line(run, "run")
        # what the user wrote stays: the pipeline itself, its manifest, their notes
        body = text if isinstance(text, bytes) else text.encode()
        if (proj / "pipeline.yaml").read_bytes() != body or (proj / "city.yaml").read_text() != MANIFEST:
            c.problem("deleted_user_file", "the run replaced pipeline.yaml or city.yaml")
        r.check_planted(planted)
        r.settle(proj, lambda: (proj / "pipeline.yaml").write_text(PIPELINE))


def edit(old: str, new: str, base: str = PIPELINE) -> str:
    assert base.count(old) == 1, old
    return base.replace(old, new)


def add_hostile(name: str, text: str | bytes | Callable[[Round], str | bytes], *, must_refuse: bool = True,
                quick: bool = False, expect: str | None = None, cls: str = "pipeline-file") -> None:
    def fn(r: Round, c: Case) -> None:
        hostile_file(r, c, text(r) if callable(text) else text, must_refuse, expect=expect)
    CASES.append(Case(name, cls, fn, quick=quick, hostile_file=True))


WS = "workspace: ws\n"
# issue 37, item 6, exactly as described there
add_hostile("item6: workspace: ~nosuchuser/ws", edit(WS, "workspace: ~nosuchuser/ws\n"), quick=True)
add_hostile("item6: workspace: \"ws\\0x\"", edit(WS, 'workspace: "ws\\0x"\n'))
add_hostile("item6: publish 'outputs/{.ply'", edit("publish:\n", "publish:\n  'outputs/{.ply': merge.scene.ply\n"))
add_hostile("item6: publish 'outputs/{style:>99999999999}.ply'",
            edit("publish:\n", "publish:\n  'outputs/{style:>99999999999}.ply': dictionary.dictionary\n"), quick=True)
add_hostile("item6: plugins: ['']", "plugins: ['']\n" + PIPELINE)
add_hostile("item6: plugins: ['.rel']", "plugins: ['.rel']\n" + PIPELINE)
for n in (1000, 3000):
    chain = "".join(f"  - {{name: s{i}, uses: ingest{', inputs: {x: s%d}' % (i + 1) if i + 1 < n else ''}}}\n"
                    for i in range(n))
    add_hostile(f"item6: chain of {n} stages", f"workspace: ws\ndataset: city.yaml\nstages:\n{chain}")
    cycle = "".join(f"  - {{name: s{i}, uses: partition, inputs: {{manifest: s{(i + 1) % n}}}}}\n" for i in range(n))
    add_hostile(f"item6: cycle of {n} stages", f"workspace: ws\ndataset: city.yaml\nstages:\n{cycle}")
add_hostile("item6: styles: {'a/b': ...}", edit("stages:\n", "styles: {'a/b': ds/styles/sunset/images/ref_00.png}\nstages:\n"),
            quick=True)
add_hostile("item6: styles: {\"a\\0b\": ...}", edit("stages:\n", "styles: {\"a\\0b\": ds/styles/sunset/images/ref_00.png}\nstages:\n"))
add_hostile("item6: no_workers_timeout: .inf", edit("retries: 0}", "retries: 0, no_workers_timeout: .inf}"))
add_hostile("item6: 50 MB of comments", lambda r: PIPELINE + ("# " + "x" * 98 + "\n") * 500_000)
add_hostile("item6: 5 MB list under an unknown key", lambda r: PIPELINE + "junk:\n" + "- 1\n" * 1_300_000)
add_hostile("item6: 50 MB list", lambda r: PIPELINE + "junk: [" + "1," * 25_000_000 + "1]\n")
add_hostile("item6: 1 MB workspace w/w/w/...", edit(WS, "workspace: " + "w/" * 500_000 + "w\n"))
# styles and partition values beyond the two
for label, value in [("..", "'..'"), ("a,b", "'a,b'"), ("a=b", "'a=b'"), ("tab", '"a\\tb"'), ("U+200F", '"a\\u200fb"'),
                     ("101 bytes", "'" + "s" * 101 + "'"), ("empty", "''"), ("a\\\\b", "'a\\b'"), ("null", "~")]:
    add_hostile(f"style name {label}", edit("stages:\n", f"styles: {{{value}: ds/styles/sunset/images/ref_00.png}}\nstages:\n"))
add_hostile("style reference /etc/passwd (not an image)", edit("stages:\n", "styles: {x: /etc/passwd}\nstages:\n"),
            must_refuse=False)
add_hostile("style reference matching nothing", edit("stages:\n", "styles: {x: 'nothing/*.png'}\nstages:\n"))

# YAML itself
BOMB = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(f"{chr(98 + i)}: &{chr(98 + i)} [{','.join(['*' + chr(97 + i)] * 9)}]\n"
                                               for i in range(8))
add_hostile("alias bomb (billion laughs) at the top", BOMB + PIPELINE, quick=True)
add_hostile("alias bomb inside params", edit("params: {grid: [2, 1]}", "params: {grid: [2, 1], junk: *i}", BOMB + PIPELINE))
add_hostile("deep nesting 100,000", lambda r: PIPELINE + "junk: " + "[" * 100_000 + "]" * 100_000 + "\n")
add_hostile("5,000-digit integer", edit("iterations: 5", "iterations: " + "9" * 5000))
add_hostile("50,010 values in a flow list", lambda r: PIPELINE + "junk: [" + ",".join(["1"] * 50_010) + "]\n")
add_hostile("duplicate top-level key", PIPELINE + "workspace: ws2\n")
add_hostile("duplicate stage param", edit("iterations: 5,", "iterations: 5, iterations: 6,"))
add_hostile("not UTF-8", PIPELINE.encode() + b"# \xff\xfe\n")
add_hostile("a tab indentation", edit("  - {name: ingest", "\t- {name: ingest"))
add_hostile("unclosed flow mapping", edit("params: {grid: [2, 1]}", "params: {grid: [2, 1]"))
add_hostile("a list at the top", "- 1\n- 2\n")
add_hostile("an empty file", "")
add_hostile("only a comment", "# nothing\n")
add_hostile("binary garbage", lambda r: bytes(range(256)) * 40)
add_hostile("a NUL byte in the file", PIPELINE.encode().replace(b"stages:", b"sta\x00ges:"))
add_hostile("an unknown top-level key", PIPELINE + "wrokspace: ws\n")
add_hostile("a YAML tag !!python/object", PIPELINE + "junk: !!python/object/apply:os.system ['touch pwned']\n")
add_hostile("stage type of 5,000 characters", edit("uses: merge", "uses: " + "p" * 5000))
add_hostile("stage name of 101 characters", edit("{name: ingest, uses: ingest}", "{name: " + "n" * 101 + ", uses: ingest}"))
add_hostile("key of 1,000 characters", PIPELINE + "k" * 1000 + ": 1\n")
add_hostile("two stages with one name", edit("  - name: features\n", "  - name: merge\n"))
add_hostile("an input naming no stage", edit("{blocks: partition.blocks, stores:", "{blocks: nowhere.blocks, stores:"))
add_hostile("an input naming no output", edit("{blocks: partition.blocks, stores:", "{blocks: partition.nothing, stores:"))
add_hostile("a self-loop", edit("inputs: {blocks: partition.blocks, stores: reconstruct.store}",
                                "inputs: {blocks: merge.store, stores: reconstruct.store}"))
add_hostile("plugins: ['a/b']", "plugins: ['a/b']\n" + PIPELINE)
add_hostile("plugins: ['no_such_module_xyz']", "plugins: ['no_such_module_xyz']\n" + PIPELINE)
add_hostile("plugins: ['os.path']", "plugins: ['os.path']\n" + PIPELINE, must_refuse=False)
add_hostile("plugins: not a list", "plugins: 5\n" + PIPELINE)


def _plugin_with_syntax_error(r: Round) -> str:
    (r.shared / "broken_plugin.py").write_text("def f(:\n    pass\n")
    return "plugins: [broken_plugin]\n" + PIPELINE


add_hostile("plugin with a syntax error", _plugin_with_syntax_error)


def _plugin_raising(r: Round) -> str:
    (r.shared / "raising_plugin.py").write_text("raise RuntimeError('boom at import')\n")
    return "plugins: [raising_plugin]\n" + PIPELINE


add_hostile("plugin raising at import", _plugin_raising)

# path escapes: workspace, publish, dataset
for label, value in [("..", ".."), ("/", "/"), (".", "."), ("~", "~"), ("/etc", "/etc"), ("a file", "city.yaml"),
                     ("a long name", "x" * 300), ("4,097 characters", "/".join(["d" * 40] * 100)),
                     ("200 folders deep", "/".join(["d"] * 200)), ("ESC", '"ws\\e"'), ("newline", '"ws\\nx"'),
                     ("empty", "''"), ("a list", "[ws]"), ("/dev/null", "/dev/null")]:
    add_hostile(f"workspace: {label}", edit(WS, f"workspace: {value}\n"))


def _ws_symlink(target: str) -> Callable[[Round], str]:
    def make(r: Round) -> str:
        link = r.shared / "wslink"
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(os.path.expanduser(target))
        return edit(WS, "workspace: wslink\n")
    return make


add_hostile("workspace: a symlink to the home folder", _ws_symlink("~"))
add_hostile("workspace: a symlink to /", _ws_symlink("/"))
add_hostile("workspace: a symlink to the project's parent", _ws_symlink(".."))
for label, dest in [("../x.ply", "../x.ply"), ("/tmp/abs.ply", "/tmp/abs.ply"), ("a/../../y", "a/../../y"), ("..", ".."),
                    ("NUL", '"out\\0.ply"'), ("{style!r}", "'out/{style!r}.ply'"),
                    ("unpaired }", "'out/}.ply'"), ("{nosuchdim}", "'out/{nosuchdim}.ply'"),
                    ("a long name", "'" + "p" * 300 + ".ply'"), ("empty", "''")]:
    add_hostile(f"publish to {label}", edit("publish:\n", f"publish:\n  {dest}: merge.scene.ply\n"))
add_hostile("publish to the pipeline file itself", edit("publish:\n", "publish:\n  pipeline.yaml: merge.scene.ply\n"),
            must_refuse=False)
add_hostile("publish from no stage", edit("merge.scene.ply", "nowhere.scene.ply"))
add_hostile("publish an output that does not exist", edit("merge.scene.ply", "merge.nothing.ply"))


def _publish_through_symlink(r: Round) -> str:
    link = r.shared / "outlink"
    if not link.is_symlink():
        link.symlink_to("/tmp")
    return edit("publish:\n", "publish:\n  outlink/x.ply: merge.scene.ply\n")


add_hostile("publish through a symlinked folder out of the project", _publish_through_symlink)
for label, value in [("../../etc/passwd", "../../../../etc/passwd"), ("/dev/zero", "/dev/zero"), ("/", "/"),
                     ("missing", "nothing.yaml"), ("NUL", '"city\\0.yaml"'), ("a long name", "'" + "m" * 300 + ".yaml'"),
                     ("the pipeline itself", "hostile.yaml")]:
    add_hostile(f"dataset: {label}", edit("dataset: city.yaml\n", f"dataset: {value}\n"))


def _manifest(text: str | bytes) -> Callable[[Round], str]:
    def make(r: Round) -> str:
        (r.shared / "hostile_manifest.yaml").write_bytes(text if isinstance(text, bytes) else text.encode())
        return edit("dataset: city.yaml\n", "dataset: hostile_manifest.yaml\n")
    return make


for label, text in [("root: /", edit("root: ds", "root: /", MANIFEST)),
                    ("root: ../../..", edit("root: ds", "root: ../../..", MANIFEST)),
                    ("root: NUL", edit("root: ds", 'root: "d\\0s"', MANIFEST)),
                    ("alias bomb", BOMB + MANIFEST),
                    ("reader: nosuch", edit("reader: colmap", "reader: nosuch", MANIFEST)),
                    ("sequences: ['a/b']", edit("sequences: ['0']", "sequences: ['a/b']", MANIFEST)),
                    ("test_every: -1", edit("test_every: 8", "test_every: -1", MANIFEST)),
                    ("test_every: 1:30", edit("test_every: 8", "test_every: 1:30", MANIFEST)),
                    ("synthetic size: huge", edit("size: tiny", "size: huge", MANIFEST)),
                    ("synthetic seed: .nan", edit("seed: 0", "seed: .nan", MANIFEST)),
                    ("synthetic kind: nosuch", edit("kind: city", "kind: nosuch", MANIFEST)),
                    ("reference ../../etc/passwd", edit("styles/sunset/images/*.png", "../../../../etc/passwd", MANIFEST)),
                    ("duplicate key", MANIFEST + "name: again\n"),
                    ("not UTF-8", MANIFEST.encode() + b"# \xff\xfe\n")]:
    add_hostile(f"manifest {label}", _manifest(text), cls="manifest-file")

# hostile values for every kind of knob (the "wrong types" and YAML 1.1 traps)
KNOBS = {
    "reconstruct.iterations (int)": "iterations: 5",
    "partition.grid (int list)": "grid: [2, 1]",
    "dictionary.clusters (int)": "clusters: 4",
    "reconstruct.sh_degree (bounded int)": "sh_degree: 0",
    "features.encoder.name (choice)": "encoder: {name: labels}}",
    "scheduler.workers (int)": "workers: 0",
    "scheduler.retries (int)": "retries: 0",
}
VALUES = ["-5", "1e29", "100000000000000000000000000000", ".nan", ".inf", "1:30", "yes", "'ü'", "''", "[]", "{}", "no"]
for i, (knob, token) in enumerate(KNOBS.items()):
    key = token.split(":")[0]
    # each knob gets six of the values, the first knob the issue's `1:30`; every value meets several knobs
    for value in ([VALUES[(i * 5 + j) % len(VALUES)] for j in range(6)] if i else VALUES[:6]):
        new = f"{key}: {{name: {value}}}}}" if key == "encoder" else f"{key}: {value}"
        add_hostile(f"knob {knob} = {value}", edit(token, new), cls="knob",
                    quick=(knob.startswith("reconstruct.iterations") and value in ("1:30", ".nan")))
add_hostile("knob reconstruct.iterations = yes (YAML 1.1 boolean)", edit("iterations: 5", "iterations: yes"), cls="knob")
for knob, token, value in [("reconstruct.iterations", "iterations: 5", "0"), ("partition.grid", "grid: [2, 1]", "[0, 2]"),
                           ("partition.grid", "grid: [2, 1]", "[2, 2, 2]"), ("reconstruct.sh_degree", "sh_degree: 0", "9"),
                           ("reconstruct.checkpoint_every", "checkpoint_every: 0", "-1"),
                           ("reconstruct.densify_from", "densify_from: 100", "true"),
                           ("reconstruct.resolution_scale (float)", "sh_degree: 0", "sh_degree: 0, resolution_scale: 0"),
                           ("reconstruct.resolution_scale (float)", "sh_degree: 0", "sh_degree: 0, resolution_scale: .nan"),
                           ("reconstruct.crop_points_to_block (bool)", "sh_degree: 0", "sh_degree: 0, crop_points_to_block: 1"),
                           ("reconstruct.crop_points_to_block (bool)", "sh_degree: 0", "sh_degree: 0, crop_points_to_block: no"),
                           ("reconstruct.crop_points_to_block (bool)", "sh_degree: 0", "sh_degree: 0, crop_points_to_block: 'true'"),
                           ("reconstruct.background (float list)", "sh_degree: 0", "sh_degree: 0, background: [2.0, 0, 0]"),
                           ("scheduler.no_workers_timeout (float)", "retries: 0", "retries: 0, no_workers_timeout: 0"),
                           ("scheduler.no_workers_timeout (float)", "retries: 0", "retries: 0, no_workers_timeout: -.inf"),
                           ("scheduler.no_workers_timeout (float)", "retries: 0", "retries: 0, no_workers_timeout: 1.0e+400"),
                           ("an unknown param", "clusters: 4", "clusters: 4, clusterz: 4"),
                           ("partition: nosuch", "    partition: block\n", "    partition: nosuch\n")]:
    add_hostile(f"knob {knob} = {value}", edit(token, value if ":" in value else f"{token.split(':')[0]}: {value}"),
                cls="knob")


# ---------------------------------------------------------------------------
# the command line's own options


def add_cli(name: str, args: list[str], quick: bool = False) -> None:
    def fn(r: Round, c: Case) -> None:
        shared = r.shared
        before = fingerprint(shared)
        call = r.fpgs(*args, cwd=shared)
        c.record.update(rc=call.rc, line=call.first(), cpu_s=round(call.cpu, 3))
        r.expect(call.rc != 0, "accepted")
        r.one_line(call)
        if call.cpu > SLOW_S:
            c.problem("slow", f"took {call.cpu:.2f} CPU s")
        if fingerprint(shared) != before:
            c.problem("wrote_on_refusal", "the refused command wrote into the project")
            shutil.rmtree(shared)
            shutil.copytree(r.scratch / "A", shared, symlinks=True)
    CASES.append(Case(name, "cli-option", fn, quick=quick, hostile_file=True))


for a in (["run", "pipeline.yaml", "--workers", "-3"], ["run", "pipeline.yaml", "-w", "5000"],
          ["resume", "pipeline.yaml", "--retries", "-1"], ["run", "pipeline.yaml", "--retries", "101"],
          ["run", "pipeline.yaml", "--force", "nosuchstage"], ["run", "pipeline.yaml", "--workers", "nan"],
          ["plan", "nosuch.yaml"], ["plan", "/dev/zero"], ["plan", "ds"], ["status", "pipeline.yaml\x01"],
          ["export", "ws", "--ply", "x.ply"],
          ["export", "nosuch.zarr", "--ply", "x.ply"]):
    add_cli("cli: " + " ".join(x if x.isprintable() else repr(x) for x in a), a, quick=a[:2] == ["plan", "/dev/zero"])


# ---------------------------------------------------------------------------
# kill -9 at several points, then resume


def kill_case(r: Round, c: Case, *, drop: list[str], wait: Callable[[Path], bool] | None, after_s: float | None = None,
              args: tuple[str, ...] = (), source: Path | None = None) -> None:
    proj = r.fresh(c.name, source)
    for stage in drop:
        shutil.rmtree(proj / "ws" / "artifacts" / stage, ignore_errors=True)
    proc = r.background("run", "pipeline.yaml", "--no-progress", *args, cwd=proj)
    t0 = time.monotonic()
    hit = False
    while time.monotonic() - t0 < r.timeout and proc.poll() is None:
        if (after_s is not None and time.monotonic() - t0 >= after_s) or (wait is not None and wait(proj)):
            hit = True
            break
        time.sleep(0.02)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    proc.stderr.close()
    c.record["killed_at_s"] = round(time.monotonic() - t0, 2)
    c.record["kill_point_reached"] = hit
    if not hit:
        c.record["note"] = "the run ended before the kill point (timing on a busy machine)"
    r.settle(proj, killed=True, verify=True)
    left = [p for p in proj.rglob(".tmp-*")]
    if left:
        c.problem("expectation", f"{len(left)} .tmp-* folder(s) left after resume: {left[0]}")


def _tmp_in(stage: str, ws: str = "ws") -> Callable[[Path], bool]:
    return lambda proj: any((proj / ws / "artifacts" / stage).glob("*/.tmp-*"))


def _committed(stage: str, n: int = 1) -> Callable[[Path], bool]:
    return lambda proj: len(list((proj / "ws" / "artifacts" / stage).glob("*/*/_meta.json"))) >= n


def _generating(proj: Path) -> bool:
    return any(proj.glob(".fpgs-flow-samples/ds/workspace/artifacts/synth/_/.tmp-*/dataset/images/*.png"))


def add_kill(name: str, quick: bool = False, **kw: Any) -> None:
    def fn(r: Round, c: Case) -> None:
        source = r.scratch / "G" if kw.get("generation") else None
        opts = {k: v for k, v in kw.items() if k != "generation"}
        if source is not None:
            opts.setdefault("drop", [])
        kill_case(r, c, source=source, **opts)
    CASES.append(Case(name, "kill", fn, quick=quick))


ALL = list(BELOW)
add_kill("item1: kill -9 at 1.5 s of a run that generates its dataset", generation=True, wait=None, after_s=1.5)
add_kill("kill -9 inside the dataset generation (a half dataset written)", generation=True, wait=_generating)
add_kill("kill -9 inside ingest", drop=ALL, wait=_tmp_in("ingest"))
add_kill("kill -9 right after the first commit", drop=ALL, wait=_committed("ingest"))
add_kill("kill -9 inside the first block", drop=["reconstruct", "merge"], wait=_tmp_in("reconstruct"))
add_kill("kill -9 after one of two blocks committed", drop=["reconstruct", "merge"], wait=_committed("reconstruct"))
add_kill("kill -9 inside the merge", drop=["merge"], wait=_tmp_in("merge"), quick=True)
add_kill("kill -9 inside the dictionary (the last task)", drop=["dictionary"], wait=_tmp_in("dictionary"))
add_kill("kill -9 of a --workers 2 run inside a block", drop=["reconstruct", "merge"], wait=_tmp_in("reconstruct"),
         args=("--workers", "2"))
add_kill("kill -9 while publishing (after the merge commit)", drop=["merge"], wait=_committed("merge"))


# ---------------------------------------------------------------------------
# locks: a second command on a busy workspace


def lock_case(r: Round, c: Case, args: list[str], writes: bool) -> None:
    proj = r.fresh(c.name)
    for stage in ["reconstruct", "merge"]:
        shutil.rmtree(proj / "ws" / "artifacts" / stage, ignore_errors=True)
    holder = r.background("run", "pipeline.yaml", "--no-progress", cwd=proj)
    t0 = time.monotonic()
    while time.monotonic() - t0 < r.timeout and holder.poll() is None and not _tmp_in("reconstruct")(proj):
        time.sleep(0.05)
    busy = holder.poll() is None
    call = r.fpgs(*args, cwd=proj)
    still_busy = holder.poll() is None
    c.record.update(rc=call.rc, line=call.first(), holder_busy=busy and still_busy)
    if busy and still_busy:
        if writes:
            r.expect(call.rc != 0 and "in use by" in call.err, f"a writer on a busy workspace: exit {call.rc}: {call.first()}")
        else:
            r.expect(call.rc == 0, f"a reader on a busy workspace: exit {call.rc}: {call.first()}")
    r.one_line(call)
    try:
        _, err = holder.communicate(timeout=r.run_timeout)
    except subprocess.TimeoutExpired:
        os.killpg(holder.pid, signal.SIGKILL)
        _, err = holder.communicate()
        c.problem("hang", "the holder's run did not end")
    c.record["holder_rc"] = holder.returncode
    r.expect(holder.returncode == 0, f"the holder's run ended {holder.returncode}: {err.strip()[-200:]}")
    r.settle(proj)


for args, writes in [(["run", "pipeline.yaml", "--no-progress"], True), (["resume", "pipeline.yaml", "--no-progress"], True),
                     (["clean", "pipeline.yaml", "--all"], True), (["plan", "pipeline.yaml"], False),
                     (["verify", "pipeline.yaml"], False)]:
    CASES.append(Case(f"lock: {' '.join(args)} on a busy workspace", "locks",
                      lambda r, c, a=args, w=writes: lock_case(r, c, a, w)))


# ---------------------------------------------------------------------------
# read-only workspace, permission faults, a full disk


def readonly_case(r: Round, c: Case, args: list[str], ok: bool) -> None:
    proj = r.fresh(c.name)
    ro = proj / "ro"
    with r.tmpfs(ro, "64m"):
        shutil.move(str(proj / "ws"), str(ro / "ws"))
        (proj / "ws").symlink_to("ro/ws")
        r.remount(ro, "ro")
        call = r.fpgs(*args, cwd=proj)
        c.record.update(rc=call.rc, line=call.first())
        r.expect((call.rc == 0) == ok, f"exit {call.rc} on a read-only workspace: {call.first()}")
        r.one_line(call)
        r.remount(ro, "rw")
        (proj / "ws").unlink()
        shutil.move(str(ro / "ws"), str(proj / "ws"))
    r.settle(proj)


for args, ok in [(["plan", "pipeline.yaml"], True), (["verify", "pipeline.yaml"], True),
                 (["run", "pipeline.yaml", "--no-progress"], False), (["resume", "pipeline.yaml", "--no-progress"], False),
                 (["clean", "pipeline.yaml", "--all"], False)]:
    CASES.append(Case(f"read-only workspace: {' '.join(args)}", "read-only",
                      lambda r, c, a=args, o=ok: readonly_case(r, c, a, o)))


def chattr(path: Path, flag: str) -> None:
    res = subprocess.run(["chattr", flag, str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        raise Skip(f"chattr {flag} refused: {res.stderr.strip()}")


def permission_case(r: Round, c: Case, target: str, args: list[str], drop: list[str]) -> None:
    proj = r.fresh(c.name)
    for stage in drop:
        shutil.rmtree(proj / "ws" / "artifacts" / stage, ignore_errors=True)
    path = proj / target
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        path.mkdir()
    chattr(path, "+i")  # as root, chmod does not stop a write; an immutable file does
    try:
        call = r.fpgs(*args, cwd=proj)
    finally:
        chattr(path, "-i")
    c.record.update(rc=call.rc, line=call.first())
    r.one_line(call)
    r.settle(proj)


for target, args, drop in [("ws/runs", ["run", "pipeline.yaml", "--no-progress"], ["merge"]),
                           ("ws/artifacts/merge", ["run", "pipeline.yaml", "--no-progress", "--force", "merge"], []),
                           ("outputs", ["run", "pipeline.yaml", "--no-progress", "--force", "merge"], []),
                           ("ws/artifacts/partition/_", ["clean", "pipeline.yaml", "--all"], [])]:
    CASES.append(Case(f"immutable {target}: {' '.join(args)}", "permissions",
                      lambda r, c, t=target, a=args, d=drop: permission_case(r, c, t, a, d)))


def replaced_case(r: Round, c: Case, target: str, kind: str) -> None:
    proj = r.fresh(c.name)
    path = proj / target
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)
    if kind == "file":
        path.write_text("a user's file where a folder was\n")
    else:
        path.mkdir()
    for stage in ["dictionary"]:
        shutil.rmtree(proj / "ws" / "artifacts" / stage, ignore_errors=True)
    call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.one_line(call)

    def undo() -> None:
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    r.settle(proj, undo)


for target, kind in [("ws/runs", "file"), ("ws/.lock", "dir"), ("ws/artifacts/dictionary", "file")]:
    CASES.append(Case(f"{target} replaced by a {kind}", "permissions", lambda r, c, t=target, k=kind: replaced_case(r, c, t, k)))


def full_disk_run(r: Round, c: Case) -> None:
    """Item 4: a run on a 2 MB workspace."""
    proj = r.fresh(c.name)
    full = proj / "ws"  # the workspace's own place (an ingest manifest records the dataset relative to it)
    shutil.rmtree(full)
    with r.tmpfs(full, "512k"):
        call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
        c.record.update(rc=call.rc, line=call.first(), error_lines=len(call.error_lines()))
        r.expect(call.rc == 1 and re.search(r"failed \S+: .*no space left on device", call.err) is not None,
                 f"exit {call.rc}, not `failed STAGE: ... no space left ... FILE` and exit 1: {call.first()}")
        left = r.running_left(proj)
        if left:
            c.problem("running_left", f"{len(left)} task(s) left running: {', '.join(left[:4])}")
        r.remount(full, "size=64m")  # the user frees space
        res = r.fpgs("resume", "pipeline.yaml", "--no-progress", cwd=proj)
        c.record.update(resume_rc=res.rc, resume_line=res.first())
        if res.rc != 0:
            c.problem("unrecoverable", f"resume after freeing space: {res.first()}")
        bad = r.stale(proj)
        if bad:
            c.problem("stale", f"{', '.join(bad[:4])}")


def _full_disk_then_again(r: Round, c: Case, command: Callable[[Path], list[str]], size: str, freed: str,
                          leaves: str | None = None) -> None:
    """``command`` (of the project folder) writing into a tmpfs of ``size``: a one-line "no space left" (and no
    truncated ``leaves`` file); once the user has freed space (``freed``) it succeeds."""
    proj = r.fresh(c.name)
    full = proj / "full"
    args = command(proj)
    with r.tmpfs(full, size):
        call = r.fpgs(*args, cwd=proj)
        c.record.update(rc=call.rc, line=call.first())
        r.expect(call.rc != 0 and "no space left" in call.err, f"exit {call.rc}, the message does not say the disk is full: "
                 f"{call.first()}")
        r.one_line(call)
        if leaves is not None:
            r.expect(not (full / leaves).exists(), f"a truncated {leaves} was left")
        r.remount(full, f"size={freed}")
        again = r.fpgs(*args, cwd=proj)
        c.record.update(again_rc=again.rc)
        if again.rc != 0:
            c.problem("unrecoverable", f"{args[0]} after freeing space: {again.first()}")


def full_disk_export(r: Round, c: Case) -> None:
    _full_disk_then_again(r, c, lambda proj: ["export", str(next((proj / "ws" / "artifacts" / "merge").glob("*/*/store"))),
                                              "--ply", "full/scene.ply"], "64k", "16m", leaves="scene.ply")


def full_disk_synth(r: Round, c: Case) -> None:
    _full_disk_then_again(r, c, lambda proj: ["synth", "city", "--size", "tiny", "--out", "full/city"], "256k", "32m")


def full_disk_import(r: Round, c: Case) -> None:
    _full_disk_then_again(r, c, lambda proj: ["import-ply", "outputs/scene.ply", "--out", "full/store"], "64k", "16m")


CASES += [Case("item4: run on a 2 MB workspace", "full-disk", full_disk_run),
          Case("item4: export --ply onto a full disk, then again", "full-disk", full_disk_export),
          Case("item4: synth onto a full disk, then again", "full-disk", full_disk_synth),
          Case("item4: import-ply --out onto a full disk, then again", "full-disk", full_disk_import)]


# ---------------------------------------------------------------------------
# the network: a lost scheduler


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scheduler_closed_port(r: Round, c: Case, args: list[str], address: str | None = None) -> None:
    proj = r.fresh(c.name)
    shutil.rmtree(proj / "ws" / "artifacts" / "dictionary")  # a task to send to the cluster
    call = r.fpgs(*args, "--scheduler", address or f"tcp://127.0.0.1:{free_port()}", cwd=proj)
    c.record.update(rc=call.rc, line=call.first(), error_lines=len(call.error_lines()))
    r.expect(call.rc != 0, "a closed port was accepted")
    c.record.update(failed_tasks=len(task_lines(call.err, "failed")), skipped_tasks=len(task_lines(call.err, "skipped|not run")),
                    summary=call.summary())
    r.one_line(call)
    r.settle(proj)


def lost_scheduler(r: Round, c: Case) -> None:
    """Item 8: the scheduler dies mid-run; each unfinished task is reported once."""
    proj = r.fresh(c.name)
    for stage in ["reconstruct", "merge", "features", "dictionary"]:
        shutil.rmtree(proj / "ws" / "artifacts" / stage, ignore_errors=True)
    port = free_port()
    sched = subprocess.Popen(["dask", "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard",
                              "--dashboard-address", "127.0.0.1:0"], cwd=proj, env=r.env, start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen(["dask", "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1", "--nworkers", "1",
                               "--no-dashboard", "--host", "127.0.0.1"], cwd=proj, env=r.env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(6)
        proc = subprocess.Popen([*CLI, "run", "pipeline.yaml", "--no-progress", "--scheduler", f"tcp://127.0.0.1:{port}"],
                                cwd=proj, env=r.env, start_new_session=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        t0 = time.monotonic()
        while time.monotonic() - t0 < r.timeout and proc.poll() is None and not _tmp_in("reconstruct")(proj):
            time.sleep(0.05)
        os.killpg(sched.pid, signal.SIGKILL)
        try:
            _, err = proc.communicate(timeout=r.run_timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
            c.problem("hang", "the run did not end after its scheduler died")
    finally:
        for p in (sched, worker):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    call = Call(proc.args, proc.returncode, "", err, time.monotonic() - t0, 0.0, False)
    c.calls.append(call)
    if call.traceback:
        c.problem("traceback", err.strip().splitlines()[-1])
    summary = call.summary()
    failed, skipped = task_lines(err, "failed"), task_lines(err, "skipped|not run")
    c.record.update(rc=call.rc, failed_tasks=len(failed), skipped_tasks=len(skipped), summary=summary, line=call.first(),
                    failed_lines=sum(bool(re.match(r"\s*failed\s", ln)) for ln in err.splitlines()))
    r.expect(summary is not None and len(failed) == summary[2] and not failed & skipped,
             f"{len(failed)} tasks said failed ({len(failed & skipped)} of them also skipped) against the summary {summary}")
    r.one_line(call)
    r.settle(proj)


CASES += [Case("lost scheduler: run --scheduler (closed port)", "network",
               lambda r, c: scheduler_closed_port(r, c, ["run", "pipeline.yaml", "--no-progress"])),
          Case("lost scheduler: resume --scheduler (closed port)", "network",
               lambda r, c: scheduler_closed_port(r, c, ["resume", "pipeline.yaml", "--no-progress"])),
          Case("run --scheduler 'not a url'", "network",
               lambda r, c: scheduler_closed_port(r, c, ["run", "pipeline.yaml", "--no-progress"], "not a url")),
          Case("item8: the scheduler killed mid-run", "network", lost_scheduler)]


# ---------------------------------------------------------------------------
# same-size edits of dataset files and artifacts, with the mtime restored


def dataset_edit_case(r: Round, c: Case, rel: str, offset: int, expect_rerun: bool = True) -> None:
    proj = r.fresh(c.name)
    target = r.dataset(proj) / rel
    original = target.read_bytes()
    st = target.stat()
    same_size_edit(target, offset)
    plan = r.fpgs("plan", "pipeline.yaml", cwd=proj)
    m = PLAN_LINE.search(plan.err)
    c.record.update(plan_rc=plan.rc, plan=m.group(0) if m else plan.first())
    if plan.rc == 0:
        r.expect(not expect_rerun or (m is not None and int(m.group(1)) >= 1),
                 f"{rel} changed (same size, mtime restored) and plan says: {m.group(0) if m else plan.first()}")
    else:
        r.one_line(plan, "plan")
    run = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(rc=run.rc, line=run.first())
    # the user undoes the edit (same bytes, same mtime): resume must give the clean build back
    target.write_bytes(original)
    os.utime(target, ns=(st.st_atime_ns, st.st_mtime_ns))
    r.settle(proj)


for rel, offset in [("sparse/0/points3D.bin", 16), ("sparse/0/cameras.bin", 39), ("styles/sunset/images/ref_00.png", -40),
                    ("semantics/__FIRST__", -40), ("images/__FIRST__", 200)]:
    def fn(r: Round, c: Case, rel: str = rel, offset: int = offset) -> None:
        ds = r.dataset(r.scratch / "A")
        if rel.endswith("__FIRST__"):
            rel = next(p for p in sorted((ds / rel.split("/")[0]).rglob("*")) if p.is_file()).relative_to(ds).as_posix()
        if not (ds / rel).is_file():
            alt = next(iter(sorted(ds.rglob(Path(rel).name))), None)
            if alt is None:
                raise Skip(f"the dataset has no {rel}")
            rel = alt.relative_to(ds).as_posix()
        dataset_edit_case(r, c, rel, offset, expect_rerun=not rel.endswith("scene.json"))
    CASES.append(Case(f"same-size edit, mtime restored: dataset {rel}", "same-size", fn))


def artifact_edit_case(r: Round, c: Case, stage: str, pick: Callable[[Path], Path]) -> None:
    proj = r.fresh(c.name)
    art = next((proj / "ws" / "artifacts" / stage).glob("*/*/_meta.json")).parent
    victim = pick(art)
    same_size_edit(victim, max(0, victim.stat().st_size // 2))
    v = r.fpgs("verify", "pipeline.yaml", cwd=proj)
    rel = victim.relative_to(art).as_posix()
    c.record.update(rc=v.rc, line=v.first())
    r.expect(v.rc == 1 and rel in v.out + v.err, f"verify exit {v.rc} and does not name {rel}: {v.first()}")
    r.settle(proj, verify=True)


def _largest(pattern: str) -> Callable[[Path], Path]:
    return lambda art: max((p for p in art.glob(pattern) if p.is_file()), key=lambda p: p.stat().st_size)


for stage, pattern in [("merge", "store/**/c/**/*"), ("merge", "scene.ply"), ("partition", "blocks/blocks.json"),
                       ("features", "features.zarr/**/*"), ("dictionary", "dictionary/*")]:
    CASES.append(Case(f"same-size edit, mtime restored: artifact {stage}/{pattern}", "same-size",
                      lambda r, c, s=stage, p=pattern: artifact_edit_case(r, c, s, _largest(p)),
                      quick=(stage, pattern) == ("partition", "blocks/blocks.json")))


def item2_label_map(r: Round, c: Case) -> None:
    proj = r.fresh(c.name)
    ds = r.dataset(proj)
    target = ds / "styles" / "sunset" / "semantics" / "ref_00.png"
    if not target.is_file():
        raise Skip("the dataset has no styles/sunset/semantics/ref_00.png")
    original = target.read_bytes()
    # another map: the labels of the left half mirrored (the sample's three
    # styles share one map, so copying a sibling changes nothing)
    import numpy as np
    from PIL import Image
    labels = np.array(Image.open(target))
    half = labels.shape[1] // 2
    labels[:, :half] = labels[:, :half][:, ::-1].copy()
    labels[0, 0] = 21 if labels[0, 0] != 21 else 7
    Image.fromarray(labels).save(target)
    plan = r.fpgs("plan", "pipeline.yaml", cwd=proj)
    m = PLAN_LINE.search(plan.err)
    c.record.update(plan=m.group(0) if m else plan.first())
    r.expect(m is not None and int(m.group(1)) >= 1, f"the label map changed and plan says: {m.group(0) if m else plan.first()}")
    run = r.fpgs("run", "pipeline.yaml", "--no-progress", "--force", "dictionary", cwd=proj)
    c.record.update(rc=run.rc, line=run.first())
    # the user puts the old map back: resume must give the clean build's dictionary again
    target.write_bytes(original)
    r.settle(proj)


def item3_blocks_json(r: Round, c: Case) -> None:
    proj = r.fresh(c.name)
    art = next((proj / "ws" / "artifacts" / "partition").glob("*/*/_meta.json")).parent
    blocks = art / "blocks" / "blocks.json"
    text = blocks.read_text()
    digits = [m.start() for m in re.finditer(r"[1-8]", text)]
    pos = digits[len(digits) // 2]
    edited = text[:pos] + str(int(text[pos]) + 1) + text[pos + 1:]
    st = blocks.stat()
    blocks.write_text(edited)
    os.utime(blocks, ns=(st.st_atime_ns, st.st_mtime_ns))
    run = r.fpgs("run", "pipeline.yaml", "--no-progress", "--force", "merge", cwd=proj)
    c.record.update(rc=run.rc, line=run.first())
    res = r.fpgs("resume", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(first_resume_rc=res.rc, first_resume=(res.summary() or ()))
    r.settle(proj, verify=True)
    again = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    r.expect(again.summary() is not None and again.summary()[0] == 0, f"a further run executes: {again.first()}")


CASES += [Case("item2: a style's label map replaced by another map", "input-closure", item2_label_map),
          Case("item3: blocks.json edited, run --force merge, resume", "input-closure", item3_blocks_json)]


def item9_reproducible(r: Round, c: Case) -> None:
    """Two clean builds (workers 0 and workers 2, separate workspaces,
    the dataset generated twice): byte-identical artifacts."""
    shared = sorted(set(r.ref) & set(r.ref_b))
    c.record["keys_compared"] = len(shared)
    c.record["only_in_one"] = sorted("/".join(k) for k in set(r.ref) ^ set(r.ref_b))[:10]
    if set(r.ref) != set(r.ref_b):
        c.problem("expectation", f"the two clean builds have different keys: {', '.join(c.record['only_in_one'][:4])}")
    bad = sorted(r.irreproducible)
    c.record["differ"] = ["/".join(k) + ": " + ", ".join(sorted(
        f for f in set(r.ref[k]) | set(r.ref_b[k]) if r.ref[k].get(f) != r.ref_b[k].get(f))[:3]) for k in bad]
    if bad:
        c.problem("expectation", f"{len(bad)} artifact(s) differ between two clean builds: {'; '.join(c.record['differ'][:4])}")


def moved_workspace(r: Round, c: Case) -> None:
    """The same pipeline with its workspace one folder deeper: the keys are
    the clean build's, so must the bytes be."""
    proj = r.fresh(c.name)
    shutil.rmtree(proj / "ws")
    (proj / "pipeline.yaml").write_text(edit(WS, "workspace: deeper/ws\n"))
    call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.expect(call.rc == 0, f"the run failed: {call.first()}")
    found = {(m.parent.parent.parent.name, m.parent.parent.name, m.parent.name): m.parent
             for m in (proj / "deeper" / "ws").glob("artifacts/*/*/*/_meta.json")}
    same = [k for k in found if k in r.ref]
    c.record["same_keys"] = len(same)
    bad = [k for k in same if k not in r.irreproducible and tree_digests(found[k]) != r.ref[k]]
    if bad:
        diff = {"/".join(k): sorted(f for f, d in tree_digests(found[k]).items() if r.ref[k].get(f) != d)[:3] for k in bad}
        c.problem("stale", f"same key, other bytes: {diff}")


CASES += [Case("item9: two clean builds give byte-identical artifacts", "reproducible", item9_reproducible),
          Case("item9: the workspace one folder deeper gives the same artifacts", "reproducible", moved_workspace)]


# ---------------------------------------------------------------------------
# bad data files


def ply_case(r: Round, c: Case, mutate: Callable[[bytes, int, int, list[str]], bytes], must_refuse: bool = True) -> None:
    proj = r.fresh(c.name)
    src = proj / "outputs" / "scene.ply"
    data = src.read_bytes()
    body, count, names = ply_layout(src)
    bad = proj / "bad.ply"
    bad.write_bytes(mutate(data, body, count, names))
    call = r.fpgs("import-ply", "bad.ply", "--out", "imported", cwd=proj)
    c.record.update(rc=call.rc, line=call.first(), cpu_s=round(call.cpu, 3))
    if must_refuse:
        r.expect(call.rc != 0, "imported with exit 0")
        r.expect(not (proj / "imported").exists() or call.rc == 0, "a refused import left its --out folder")
    r.one_line(call)
    if call.cpu > SLOW_S:
        c.problem("slow", f"took {call.cpu:.2f} CPU s")


def _set_float(data: bytes, body: int, names: list[str], row: int, prop: str, value: float) -> bytes:
    out = bytearray(data)
    struct.pack_into("<f", out, body + (row * len(names) + names.index(prop)) * 4, value)
    return bytes(out)


def _byteswap_body(data: bytes, body: int, count: int, names: list[str]) -> bytes:
    head = data[:body].replace(b"binary_little_endian", b"binary_big_endian")
    return head + data[body:]


PLY_CASES: dict[str, Callable[[bytes, int, int, list[str]], bytes]] = {
    "NaN in x": lambda d, b, n, names: _set_float(d, b, names, 3, "x", float("nan")),
    "inf in scale_0": lambda d, b, n, names: _set_float(d, b, names, 5, "scale_0", float("inf")),
    "-inf in opacity": lambda d, b, n, names: _set_float(d, b, names, 0, "opacity", float("-inf")),
    "NaN in rot_0": lambda d, b, n, names: _set_float(d, b, names, n - 1, "rot_0", float("nan")),
    "a little-endian body declared binary_big_endian": _byteswap_body,
    "truncated in the body": lambda d, b, n, names: d[: b + (len(d) - b) // 2 + 3],
    "truncated in the header": lambda d, b, n, names: d[: b // 2],
    "a header declaring 10^12 vertices": lambda d, b, n, names: d.replace(f"element vertex {n}\n".encode(),
                                                                           b"element vertex 1000000000000\n"),
    "a header declaring -1 vertices": lambda d, b, n, names: d.replace(f"element vertex {n}\n".encode(), b"element vertex -1\n"),
    "a body longer than declared": lambda d, b, n, names: d + d[b: b + 4 * len(names) * 3],
    "no x property": lambda d, b, n, names: d.replace(b"property float x\n", b"property float q\n"),
    "random bytes": lambda d, b, n, names: os.urandom(4096),
    "an empty file": lambda d, b, n, names: b"",
    "an ASCII ply with nan": lambda d, b, n, names: (
        b"ply\nformat ascii 1.0\nelement vertex 2\n" + b"".join(f"property float {p}\n".encode() for p in names)
        + b"end_header\n" + (" ".join(["nan"] + ["0.1"] * (len(names) - 1)) + "\n").encode()
        + (" ".join(["0.1"] * len(names)) + "\n").encode()),
}
for label, mutate in PLY_CASES.items():
    CASES.append(Case(f"item7: import-ply of a .ply with {label}", "bad-data", lambda r, c, m=mutate: ply_case(r, c, m),
                      quick=label in ("NaN in x", "a little-endian body declared binary_big_endian"), hostile_file=True))


def colmap_case(r: Round, c: Case, name: str, mutate: Callable[[bytes], bytes], expect: str = "",
                through: str = "pipeline") -> None:
    """A hostile COLMAP file: through the pipeline (ingest fails in one line,
    and after the user restores the file resume completes) or `ingest colmap`."""
    proj = r.fresh(c.name)
    ds = r.dataset(proj)
    target = next(ds.glob(f"sparse/**/{name}"))
    original = target.read_bytes()
    target.write_bytes(mutate(original))
    if through == "pipeline":
        call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
        failed = [ln for ln in call.err.splitlines() if re.match(r"\s*failed ingest", ln)]
        c.record.update(rc=call.rc, line=(failed or [call.first()])[0][:300], cpu_s=round(call.cpu, 3))
        r.expect(call.rc != 0, "the run accepted it")
        if expect:
            r.expect(expect in call.err, f"the error does not name {expect!r}: {(failed or [call.first()])[0][:200]}")
        r.settle(proj, lambda: target.write_bytes(original))
    else:
        call = r.fpgs("ingest", "colmap", str(ds), "--out", "manifest_out", cwd=proj)
        c.record.update(rc=call.rc, line=call.first(), cpu_s=round(call.cpu, 3))
        r.expect(call.rc != 0, "ingest accepted it")
        if expect:
            r.expect(expect in call.err, f"the error does not name {expect!r}: {call.first()}")
        r.one_line(call)
        if call.cpu > SLOW_S:
            c.problem("slow", f"took {call.cpu:.2f} CPU s")
        target.write_bytes(original)
        again = r.fpgs("ingest", "colmap", str(ds), "--out", "manifest_out", cwd=proj)
        c.record["again_rc"] = again.rc
        if again.rc != 0:
            c.problem("unrecoverable", f"ingest of the restored dataset into the same --out: {again.first()}")


def _pack_at(offset: int, fmt: str, value: float) -> Callable[[bytes], bytes]:
    def mutate(data: bytes) -> bytes:
        out = bytearray(data)
        struct.pack_into(fmt, out, offset, value)
        return bytes(out)
    return mutate


# cameras.bin: u64 count; per camera i32 id, i32 model, u64 width, u64 height, f64 params (fx first)
# frames.bin: u64 count; per frame u32 frame id, u32 rig id, f64 qw qx qy qz tx ty tz, ...
# points3D.bin: u64 count; per point u64 id, f64 x y z, ...
COLMAP = [
    ("cameras.bin negative focal length", "cameras.bin", _pack_at(32, "<d", -6.0), "cameras.bin", "pipeline"),
    ("cameras.bin zero focal length", "cameras.bin", _pack_at(32, "<d", 0.0), "cameras.bin", "cli"),
    ("cameras.bin NaN focal length", "cameras.bin", _pack_at(32, "<d", float("nan")), "cameras.bin", "cli"),
    ("cameras.bin width 0", "cameras.bin", _pack_at(16, "<Q", 0), "cameras.bin", "cli"),
    ("cameras.bin unknown model id", "cameras.bin", _pack_at(12, "<i", 99), "cameras.bin", "cli"),
    ("cameras.bin truncated", "cameras.bin", lambda d: d[:20], "cameras.bin", "cli"),
    ("cameras.bin empty", "cameras.bin", lambda d: b"", "cameras.bin", "cli"),
    ("points3D.bin truncated", "points3D.bin", lambda d: d[: len(d) // 2 + 3], "points3D.bin", "pipeline"),
    ("points3D.bin a count of 10^12", "points3D.bin", _pack_at(0, "<Q", 10 ** 12), "points3D.bin", "cli"),
    ("points3D.bin NaN coordinate", "points3D.bin", _pack_at(16, "<d", float("nan")), "points3D.bin", "cli"),
    ("images.bin truncated", "images.bin", lambda d: d[: len(d) // 3], "images.bin", "cli"),
    ("images.bin a count of 2^63", "images.bin", _pack_at(0, "<Q", 2 ** 63), "images.bin", "cli"),
    ("item10: frames.bin NaN pose", "frames.bin", _pack_at(16, "<d", float("nan")), "frames.bin", "cli"),
    ("frames.bin zero quaternion", "frames.bin", lambda d: d[:16] + b"\0" * 32 + d[48:], "frames.bin", "cli"),
    ("rigs.bin truncated", "rigs.bin", lambda d: d[: max(1, len(d) // 2)], "rigs.bin", "cli"),
]
for label, name, mutate, expect, through in COLMAP:
    CASES.append(Case(f"item7: {label} ({'run' if through == 'pipeline' else 'ingest colmap'})", "bad-data",
                      lambda r, c, n=name, m=mutate, e=expect, t=through: colmap_case(r, c, n, m, e, t),
                      quick=label.startswith("cameras.bin negative"), hostile_file=through == "cli"))


def image_case(r: Round, c: Case, mutate: Callable[[Path], None], what: str) -> None:
    proj = r.fresh(c.name)
    ds = r.dataset(proj)
    target = next(p for p in sorted((ds / what).rglob("*.png")))
    original = target.read_bytes()
    mutate(target)
    call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.expect(call.rc != 0 and target.name in call.err, f"exit {call.rc}, the error does not name {target.name}: {call.first()}")

    def undo() -> None:
        if target.is_dir():
            shutil.rmtree(target)
        target.write_bytes(original)
    r.settle(proj, undo)


for label, mutate, what in [
        ("a truncated training image", lambda p: p.write_bytes(p.read_bytes()[:100]), "images"),
        ("a training image replaced by a folder", lambda p: (p.unlink(), p.mkdir()), "images"),
        ("a truncated style reference", lambda p: p.write_bytes(p.read_bytes()[:100]), "styles/sunset/images")]:
    CASES.append(Case(f"item7: {label}", "bad-data", lambda r, c, m=mutate, w=what: image_case(r, c, m, w)))


def kitti_case(r: Round, c: Case, rel: str, mutate: Callable[[str], str], expect: str) -> None:
    proj = r.fresh(c.name)
    drive = proj / "drive"
    shutil.copytree(r.scratch / "drive", drive, symlinks=True)
    target = next(drive.glob(rel))
    target.write_text(mutate(target.read_text()))
    if target.name == "cam0_to_world.txt":  # read only where poses.txt is absent
        next(drive.glob("data_poses/*/poses.txt")).unlink()
    call = r.fpgs("ingest", "kitti360", "drive", "--sequence", "2013_05_28_drive_0000_sync", "--cameras", "00,01",
                  "--out", "drive_manifest", cwd=proj)
    c.record.update(rc=call.rc, line=call.first(), cpu_s=round(call.cpu, 3))
    r.expect(call.rc != 0, "ingest accepted it")
    r.expect(expect in call.err, f"the error does not name {expect}: {call.first()}")
    r.one_line(call)
    if call.cpu > SLOW_S:
        c.problem("slow", f"took {call.cpu:.2f} CPU s")


def _replace_number(line_no: int, col: int, value: str) -> Callable[[str], str]:
    def mutate(text: str) -> str:
        lines = text.splitlines()
        parts = lines[line_no].split()
        parts[col] = value
        lines[line_no] = " ".join(parts)
        return "\n".join(lines) + "\n"
    return mutate


for label, rel, mutate, expect in [
        ("poses.txt with NaN", "data_poses/*/poses.txt", _replace_number(0, 4, "nan"), "poses.txt"),
        ("poses.txt with inf", "data_poses/*/poses.txt", _replace_number(1, 12, "inf"), "poses.txt"),
        ("poses.txt with a short row", "data_poses/*/poses.txt", lambda t: t.replace(t.splitlines()[0], t.splitlines()[0][:20], 1),
         "poses.txt"),
        ("cam0_to_world.txt with NaN", "data_poses/*/cam0_to_world.txt", _replace_number(0, 4, "nan"), "cam0_to_world.txt"),
        ("perspective.txt negative focal", "calibration/perspective.txt",
         lambda t: re.sub(r"(P_rect_00: )(\S+)", r"\1-5.0", t), "perspective.txt")]:
    CASES.append(Case(f"item7: KITTI-360 {label}", "bad-data", lambda r, c, rl=rel, m=mutate, e=expect: kitti_case(r, c, rl, m, e),
                      quick=label == "poses.txt with NaN", hostile_file=True))


def failed_ingest_leaves_no_blocker(r: Round, c: Case) -> None:
    """A refused `ingest` must not leave a folder that refuses the corrected command."""
    proj = r.fresh(c.name)
    shutil.copytree(r.scratch / "drive", proj / "drive", symlinks=True)
    bad = r.fpgs("ingest", "kitti360", "drive", "--sequence", "nosuch_sequence", "--cameras", "00", "--out", "m", cwd=proj)
    c.record.update(rc=bad.rc, line=bad.first())
    good = r.fpgs("ingest", "kitti360", "drive", "--sequence", "2013_05_28_drive_0000_sync", "--cameras", "00,01",
                  "--out", "m", cwd=proj)
    c.record.update(again_rc=good.rc, again_line=good.first())
    if good.rc != 0:
        c.problem("unrecoverable", f"the corrected ingest into the same --out: {good.first()}")


def kitti_default_cameras(r: Round, c: Case) -> None:
    proj = r.fresh(c.name)
    shutil.copytree(r.scratch / "drive", proj / "drive", symlinks=True)
    call = r.fpgs("ingest", "kitti360", "drive", "--sequence", "2013_05_28_drive_0000_sync", "--out", "m", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.expect(call.rc == 0, f"ingest kitti360 with its default --cameras: {call.first()}")


CASES += [Case("a failed ingest kitti360, then the corrected one into the same --out", "bad-data",
               failed_ingest_leaves_no_blocker),
          Case("ingest kitti360 with the default --cameras", "bad-data", kitti_default_cameras)]


# ---------------------------------------------------------------------------
# clean, import and export never delete what fpgs-flow did not write


def clean_case(r: Round, c: Case, plants: list[str], args: list[str], change: str | None = None) -> None:
    proj = r.fresh(c.name)
    planted = [r.plant(proj, rel) for rel in plants]
    if change:
        (proj / "pipeline.yaml").write_text(edit("clusters: 4", change))
    call = r.fpgs(*args, cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.one_line(call)
    r.check_planted(planted)
    (proj / "pipeline.yaml").write_text(PIPELINE)
    r.settle(proj)
    r.check_planted(planted)


USER_IN_WS = ["ws/artifacts/merge/_/my_backup/keep.txt", "ws/artifacts/mystuff/sub/deeper/notes.txt", "ws/notes.txt",
              "ws/artifacts/merge/my_partition/file.txt", "ws/cache/mine.txt", "ws/runs/mine.txt", "outputs/mine.txt"]
for label, plants, args, change in [
        ("item5: clean with user folders under artifacts/", USER_IN_WS[:2], ["clean", "pipeline.yaml"], None),
        ("clean --all with user files in the workspace", USER_IN_WS, ["clean", "pipeline.yaml", "--all"], None),
        ("clean after a params change with user files", USER_IN_WS, ["clean", "pipeline.yaml"], "clusters: 3"),
        ("clean with a user file inside a current artifact", [], ["clean", "pipeline.yaml"], None)]:
    CASES.append(Case(label, "clean", lambda r, c, p=plants, a=args, ch=change: clean_case(r, c, p, a, ch)))


def clean_user_in_stale_artifact(r: Round, c: Case) -> None:
    """A user's file inside an artifact that clean would remove (a stale key)."""
    proj = r.fresh(c.name)
    (proj / "pipeline.yaml").write_text(edit("clusters: 4", "clusters: 3"))
    art = next((proj / "ws" / "artifacts" / "dictionary").glob("*/*/_meta.json")).parent
    planted = [r.plant(proj, (art / "my_analysis.txt").relative_to(proj).as_posix())]
    call = r.fpgs("clean", "pipeline.yaml", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.check_planted(planted)
    (proj / "pipeline.yaml").write_text(PIPELINE)
    r.settle(proj)


def adopt_user_project(r: Round, c: Case) -> None:
    """Item 5: `workspace: ../userproj`, a user folder that holds artifacts/ and cache/."""
    proj = r.fresh(c.name)
    user = proj.parent / f"{proj.name}-userproj"
    planted = [r.plant(user, "artifacts/thesis/ch2/figs/fig2.txt"), r.plant(user, "cache/notes.txt"),
               r.plant(user, "runs/old_run.txt")]
    (proj / "pipeline.yaml").write_text(edit(WS, f"workspace: ../{user.name}\n"))
    for args in (["run", "pipeline.yaml", "--no-progress"], ["clean", "pipeline.yaml", "--all"], ["clean", "pipeline.yaml"]):
        call = r.fpgs(*args, cwd=proj)
        c.record.setdefault("rcs", []).append(call.rc)
        c.record.setdefault("lines", []).append(call.first())
        r.one_line(call)
    r.check_planted(planted)
    (proj / "pipeline.yaml").write_text(PIPELINE)
    r.settle(proj)
    shutil.rmtree(user, ignore_errors=True)


def import_over_store(r: Round, c: Case) -> None:
    proj = r.fresh(c.name)
    first = r.fpgs("import-ply", "outputs/scene.ply", "--out", "store", cwd=proj)
    r.expect(first.rc == 0, f"the first import failed: {first.first()}")
    planted = [r.plant(proj, "store/my_notes.txt"), r.plant(proj, "store/sub/mine.txt")]
    call = r.fpgs("import-ply", "outputs/scene.ply", "--out", "store", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.one_line(call)
    r.check_planted(planted)


def export_over_user_file(r: Round, c: Case, flag: str) -> None:
    proj = r.fresh(c.name)
    store = next((proj / "ws" / "artifacts" / "merge").glob("*/*/store"))
    planted = [r.plant(proj, f"mine{flag.replace('--', '.')}")]
    call = r.fpgs("export", str(store), flag, str(planted[0][0]), cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.expect(call.rc != 0, "wrote over a user file")
    r.one_line(call)
    r.check_planted(planted)


def out_over_user_folder(r: Round, c: Case, args: list[str]) -> None:
    proj = r.fresh(c.name)
    planted = [r.plant(proj, "userdir/thesis.txt"), r.plant(proj, "userdir/figs/fig1.txt")]
    call = r.fpgs(*args, cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.expect(call.rc != 0, "wrote over a user folder")
    r.one_line(call)
    r.check_planted(planted)


def publish_over_user_file(r: Round, c: Case) -> None:
    proj = r.fresh(c.name)
    (proj / "outputs" / "scene.ply").unlink()
    planted = [r.plant(proj, "outputs/scene.ply", "my own scene\n")]
    call = r.fpgs("run", "pipeline.yaml", "--no-progress", cwd=proj)
    c.record.update(rc=call.rc, line=call.first())
    r.check_planted(planted)
    r.settle(proj)
    r.check_planted(planted)


CASES += [Case("clean with a user file inside a stale artifact", "clean", clean_user_in_stale_artifact),
          Case("item5: workspace: ../userproj (a user folder with artifacts/ and cache/)", "clean", adopt_user_project,
               quick=True),
          Case("item5: import-ply --out onto an existing store with user files", "clean", import_over_store),
          Case("export --ply onto a user file", "clean", lambda r, c: export_over_user_file(r, c, "--ply")),
          Case("export --spz onto a user file", "clean", lambda r, c: export_over_user_file(r, c, "--spz")),
          Case("synth city --out a user folder", "clean",
               lambda r, c: out_over_user_folder(r, c, ["synth", "city", "--size", "tiny", "--out", "userdir"])),
          Case("ingest colmap --out a user folder", "clean",
               lambda r, c: out_over_user_folder(r, c, ["ingest", "colmap", "ds", "--out", "userdir"])),
          Case("import-ply --out a user folder", "clean",
               lambda r, c: out_over_user_folder(r, c, ["import-ply", "outputs/scene.ply", "--out", "userdir"])),
          Case("publish onto a user's own file", "clean", publish_over_user_file)]


# ---------------------------------------------------------------------------
# driver


def build_references(r: Round, cases: list[Case]) -> None:
    """G: the project as a user writes it. A: G run clean (workers 0). B: G
    run clean again in a separate folder with --workers 2 (the dataset
    generated again). Hostile files are planned in copies of A."""
    scratch = r.scratch
    r.template(scratch / "G")
    for name, args in (("A", ()), ("B", ("--workers", "2"))):
        if name == "B" and not any(c.cls == "reproducible" for c in cases):
            continue
        shutil.copytree(scratch / "G", scratch / name)
        t0 = time.monotonic()
        call = run_cmd([*CLI, "run", "pipeline.yaml", "--no-progress", *args], scratch / name, 900, r.env)
        if call.rc != 0 or (call.summary() or (0,))[0] != N_TASKS:
            raise SystemExit(f"the clean build {name} failed ({call.rc}): {call.err.strip()[-800:]}")
        print(json.dumps({"reference": name, "seconds": round(time.monotonic() - t0, 1), "tasks": N_TASKS}), flush=True)
    r.ref = {k: tree_digests(v) for k, v in artifacts(scratch / "A").items()}
    if (scratch / "B").is_dir():
        r.ref_b = {k: tree_digests(v) for k, v in artifacts(scratch / "B").items()}
        r.irreproducible = {k for k in set(r.ref) & set(r.ref_b) if r.ref[k] != r.ref_b[k]}
    if any("kitti" in c.name.lower() for c in cases):
        call = run_cmd([*CLI, "synth", "drive", "--size", "tiny", "--out", str(scratch / "drive")], scratch, 300, r.env)
        if call.rc != 0:
            raise SystemExit(f"synth drive failed: {call.err.strip()[-400:]}")


def run_case(r: Round, c: Case) -> dict[str, Any]:
    r.case = c
    start = time.monotonic()
    try:
        c.fn(r, c)
    except Skip as exc:
        c.record["skipped"] = str(exc)
    except Exception as exc:  # a case that cannot run is itself reported, never hidden
        c.problem("expectation", f"the case itself failed: {type(exc).__name__}: {exc}")
    finally:
        for m in list(r.mounts):
            r.unmount(m)
        r.case = None
    first = c.calls[0] if c.calls else None
    rec = {"case": c.name, "class": c.cls, "cmd": cmd_text(first.args) if first else "",
           "rc": first.rc if first else None, "traceback": any(x.traceback for x in c.calls),
           "error_lines": len(first.error_lines()) if first else 0,
           "wall_s": round(first.wall, 2) if first else None, "cpu_s": round(first.cpu, 2) if first else None,
           "case_s": round(time.monotonic() - start, 1), "calls": len(c.calls), **c.record,
           "problems": c.problems, "ok": not c.problems}
    if c.problems:  # what the lead needs to see the failure without running it again
        rec["stderr"] = [{"cmd": cmd_text(x.args), "rc": x.rc, "tail": x.err.strip()[-1200:]} for x in c.calls]
    if not c.problems and not r.keep:  # a passing case's folders are not needed any more
        for folder in c.record.get("folders", []):
            shutil.rmtree(folder, ignore_errors=True)
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scratch", type=Path, required=True, help="an empty folder (or one this script made) to work in")
    ap.add_argument("--quick", action="store_true", help="only the cases marked quick, for CI (about a minute)")
    ap.add_argument("--only", default="", help="comma-separated classes (or substrings of case names) to run")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds a command may take before it counts as a hang")
    ap.add_argument("--run-timeout", type=float, default=300.0, help="the same for run and resume, which execute tasks")
    ap.add_argument("--jobs", type=int, default=3, help="cases run at the same time (each in its own folders)")
    ap.add_argument("--keep", action="store_true", help="keep every case's folder (by default only failing ones)")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--commit", default="", help="the code under test, for the summary (default: git HEAD of this checkout)")
    args = ap.parse_args(argv)
    cases = [c for c in CASES if not args.quick or c.quick]
    if args.only:
        wanted = [w.strip() for w in args.only.split(",") if w.strip()]
        cases = [c for c in cases if c.cls in wanted or any(w in c.name for w in wanted)]
    if args.list:
        for c in cases:
            print(f"{c.cls:14} {c.name}")
        print(f"{len(cases)} cases")
        return 0
    scratch = args.scratch.resolve()
    if scratch.exists() and any(scratch.iterdir()) and not (scratch / ".hostile-round").is_file():
        print(f"error: {scratch} is not empty and was not made by this script", file=sys.stderr)
        return 2
    if scratch.exists():  # an earlier round's folders
        for p in scratch.iterdir():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    scratch.mkdir(parents=True, exist_ok=True)
    (scratch / ".hostile-round").write_text("made by tools/hostile_round.py\n")
    r = Round(scratch, args.timeout, args.quick, args.keep, args.run_timeout)
    t0 = time.monotonic()
    git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    commit = args.commit or git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = not args.commit and bool(git("status", "--porcelain", "--untracked-files=no"))
    build_references(r, cases)
    # what a refusal costs at the least: the start-up of the CLI (a missing file), for the reader of the CPU times
    startup = sorted(run_cmd([*CLI, "plan", "no-such-file.yaml"], scratch, r.timeout, r.env).cpu for _ in range(3))[1]
    # the long cases first, so that the jobs end together
    order = sorted(cases, key=lambda c: c.hostile_file or c.cls in ("pipeline-file", "knob", "manifest-file"))
    records = []
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        for rec in pool.map(lambda c: run_case(r, c), order):
            print(json.dumps(rec, default=str), flush=True)
            records.append(rec)
    counts = dict.fromkeys(PROBLEM_KINDS, 0)
    for c in cases:
        for kind in {p.split(":")[0] for p in c.problems}:
            counts[kind] += 1
    hostile = [c.calls[0].cpu for c in cases if c.hostile_file and c.calls]
    skipped = [c.name for c in cases if "skipped" in c.record]
    failing = [c.name for c in cases if c.problems]
    summary = {"summary": True, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
               "commit": commit + ("+dirty" if dirty else ""), "cases": len(cases), "skipped": skipped,
               "passed": len(cases) - len(skipped) - len(failing), "failed": len(failing),
               "tracebacks": counts["traceback"] + counts["crash"], "unrecoverable": counts["unrecoverable"],
               "stale_results": counts["stale"], "deleted_user_files": counts["deleted_user_file"],
               "hostile_files_over_2s": counts["slow"], "hangs": counts["hang"], "multi_line_errors": counts["multi_line"],
               "running_left": counts["running_left"], "wrote_on_refusal": counts["wrote_on_refusal"],
               "expectations": counts["expectation"], "hostile_files": len(hostile),
               "max_hostile_cpu_s": round(max(hostile, default=0.0), 2), "startup_cpu_s": round(startup, 2),
               "irreproducible_keys": sorted("/".join(k) for k in r.irreproducible),
               "seconds": round(time.monotonic() - t0, 1), "failing": failing}
    print(json.dumps(summary), flush=True)
    return 1 if failing else 0


if __name__ == "__main__":
    sys.exit(main())
