"""A file-read tracer for tasks run in this process (``--workers 0``): the
check that a stage reads only what its key covers (input closure).

A task's key holds its upstream keys and the digests of the external files it
declares, so a task may read: the artifacts upstream of it (direct or not),
the external files of itself and of every task upstream of it, its partition
files, its own output folder, and code (the Python installation, the
packages). :func:`enable` installs a ``sys.addaudithook`` hook (once per
process: audit hooks cannot be removed) that, while a task runs inside
:func:`tracing`, records every read outside that set as a :class:`Violation`.

Also allowed: the system's folders (/usr, /etc, /dev, /proc, /sys), the
libraries' caches and settings in ~/.cache and ~/.config (but fpgs-flow's own
weights cache, ~/.cache/fpgs_flow), any .py/.pyc/.so file and installed
package metadata (code), the folders of ``sys.path`` listed by the import
system, the folders holding a declared file (a listing reads no content),
and what the task wrote or made itself (a temporary folder, a scratch file).
Not seen: events of the main thread (the run's client: planning and cache
checks; dask runs a task in a worker thread), paths relative to a directory
descriptor (shutil.rmtree's walk), and reads by C++ code: OpenCV's
``imread`` and Arrow's parquet reader raise no audit event, so
:func:`enable` wraps the entry points it is given to raise one.

Disabled (the default) it costs a task one attribute check: nothing is
installed, and :func:`tracing` is not entered.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import site
import sys
import sysconfig
import threading
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .artifacts import META_FILE
from .plan import NAMED_EXTERNAL
from .stage import registry

#: True once :func:`enable` ran; execute_task checks it before tracing
ENABLED = False


@dataclass(frozen=True)
class Violation:
    task_id: str
    event: str  # open, os.listdir, os.scandir, glob.glob
    path: str

    def __str__(self) -> str:
        return f"{self.task_id}: {self.event} {self.path}"


@dataclass
class _Active:
    task_id: str
    roots: tuple[str, ...]  # folders a task may read anything under
    files: frozenset[str]  # single files it may read
    listable: frozenset[str]  # folders holding such files (listing one reads no content)
    written: set[str]  # what the task wrote itself (a scratch file), which it may read back
    scratch: list[str]  # temporary folders it made (tempfile.mkdtemp)


_lock = threading.Lock()
_active: _Active | None = None
violations: list[Violation] = []
#: (task id, stage type) of every task run under the tracer
traced: list[tuple[str, str]] = []
_wrapped: list[tuple[Any, str, Any]] = []  # (module, name, original) of the C++ readers wrapped


def _code_roots() -> list[str]:
    """Where code and the interpreter's own data live."""
    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, sysconfig.get_paths()["stdlib"],
             *site.getsitepackages(), site.getusersitepackages(), "/dev", "/proc", "/sys", "/etc", "/usr"}
    import fpgs_flow

    roots.add(str(Path(fpgs_flow.__file__).resolve().parent))
    stages = sys.modules.get("stages")
    if stages is not None and getattr(stages, "__file__", None):
        roots.add(str(Path(stages.__file__).resolve().parent))
    # caches of the libraries themselves (matplotlib's font list, numba's kernels)
    roots.add(str(Path.home() / ".cache"))
    roots.add(str(Path.home() / ".config"))
    return sorted(r for r in roots if r)


def _norm(p: str | os.PathLike) -> str:
    return os.path.realpath(os.fspath(p))


def _upstream_artifacts(root: Path, artifact: Path, seen: dict[str, dict]) -> None:
    """``artifact`` and every artifact upstream of it (found through the keys
    recorded in their ``_meta.json``), into ``seen`` (folder -> meta)."""
    key = str(artifact)
    if key in seen:
        return
    try:
        meta = json.loads((artifact / META_FILE).read_text())
    except (OSError, ValueError):
        meta = {}
    seen[key] = meta
    for up in (meta.get("identity") or {}).get("upstream", {}).values():
        stage = str(up.get("ref", "")).split(".", 1)[0]
        keys = list(up["keys"].items()) if "keys" in up else [("*", up.get("key"))]
        for label, k in keys:
            for folder in sorted((root / stage).glob(f"{label}/{k}")) if k else []:
                _upstream_artifacts(root, folder, seen)


def declared_reads(spec: Any, out_dir: Path) -> tuple[list[str], set[str]]:
    """The folders and files the task of ``spec`` may read (see the module doc)."""
    final = Path(spec.artifact_dir)
    root = final.parents[2]  # <workspace>/artifacts
    base = Path(spec.base)
    roots = [_norm(out_dir), _norm(final)]
    files: set[str] = set()
    direct: list[Path] = []
    for v in spec.inputs.values():
        for p in (v.values() if isinstance(v, dict) else [v]):
            try:
                parts = Path(p).resolve().relative_to(root.resolve()).parts
            except ValueError:
                roots.append(_norm(p))  # an input outside the store (a test's hand-made context)
                continue
            direct.append(root / Path(*parts[:3]))
    seen: dict[str, dict] = {}
    for a in direct:
        _upstream_artifacts(root, a, seen)
    roots += [_norm(a) for a in seen]
    externals = [spec.identity.get("external", {})] + [(m.get("identity") or {}).get("external", {}) for m in seen.values()]
    for ext in externals:
        for rel in ext:
            if not rel.startswith(NAMED_EXTERNAL):  # keyed by name: its place is asked of the stage below
                files.add(_norm(base / rel))
    st = registry().get(spec.stage_type)
    if st is not None and st.external_inputs is not None:
        got = st.external_inputs(st.params_model.model_validate(spec.params), spec.dataset, spec.partition)
        files.update(_norm(q) for q in (got.values() if isinstance(got, Mapping) else got) if q is not None)
    for group in spec.partition_files.values():
        files.update(_norm(f) for f in group)
        if st is not None and st.companions is not None:
            files.update(_norm(c) for f in group for c in st.companions(Path(f)))
    return roots + _code_roots(), files


#: code wherever it lives (a pipeline's plugin modules beside it; linecache reads them for a warning)
CODE_SUFFIXES = (".py", ".pyc", ".so")


#: an installed package's metadata (entry points: the stage plugins), wherever it is installed from
METADATA = re.compile(r"\.(egg|dist)-info(/|$)")


#: where fpgs-flow downloads weights: not a library cache (a stage names the weights it reads)
OWN_CACHE = str(Path.home() / ".cache" / "fpgs_flow") + "/"


def _allowed(path: str, act: _Active) -> bool:
    if path in act.files or path.endswith(CODE_SUFFIXES) or METADATA.search(path):
        return True
    if path.startswith(OWN_CACHE):
        return False
    return any(path == r or path.startswith(r.rstrip("/") + "/") for r in act.roots)


def _hook(event: str, args: tuple) -> None:
    act = _active
    if act is None or event not in ("open", "os.listdir", "os.scandir", "glob.glob", "tempfile.mkdtemp"):
        return
    if threading.current_thread() is threading.main_thread():
        return  # the run's client (planning, the cache checks), not the task: dask runs it in a worker thread
    if event == "tempfile.mkdtemp":
        act.scratch.append(_norm(args[0]).rstrip("/") + "/")
        return
    target = args[0] if args else None
    if target is None or isinstance(target, int):
        return  # an open file descriptor (os.scandir(fd)): its opening was seen
    try:
        raw = os.fsdecode(target) if isinstance(target, (bytes, os.PathLike)) else str(target)
    except (TypeError, ValueError):
        return
    if not os.path.isabs(raw):
        # relative to a directory descriptor (shutil.rmtree's dir_fd walk) or
        # to the working folder; the stages name every file by absolute path
        return
    path = _norm(raw)
    if event == "open":
        flags = args[2] if len(args) > 2 and isinstance(args[2], int) else os.O_RDONLY
        mode = args[1] if len(args) > 1 else None
        if (flags & os.O_ACCMODE) != os.O_RDONLY or (isinstance(mode, str) and any(c in mode for c in "wax+")):
            act.written.add(path)  # a write is not a read of an input
            return
    if event == "glob.glob":
        path = path.split("*", 1)[0].rstrip("/") or "/"
    listing = event != "open"
    if path in act.written or (listing and path in act.listable):
        return
    if listing and path in {_norm(p) for p in sys.path if p}:
        return  # the import system lists the folders of sys.path for a module imported in the task
    if any(path.startswith(s) or path + "/" == s for s in act.scratch):
        return
    if not _allowed(path, act):
        with _lock:
            violations.append(Violation(act.task_id, event, path))


def _audited(func: Any, event: str = "open") -> Any:
    """``func(path, ...)`` that first raises the audit event of a read of path."""
    if getattr(func, "_fpgs_audited", False):
        return func

    @functools.wraps(func)
    def wrapper(source: Any, *args: Any, **kwargs: Any) -> Any:
        if isinstance(source, (str, bytes, os.PathLike)):
            sys.audit(event, source, "r", os.O_RDONLY)
        return func(source, *args, **kwargs)

    wrapper._fpgs_audited = True  # type: ignore[attr-defined]
    return wrapper


_installed = False


def enable(readers: Iterable[tuple[Any, str]] = ()) -> None:
    """Install the audit hook (once per process); tasks run in this process
    are traced from now on. ``readers``: (module, function name) of readers
    in C++ whose reads raise no audit event (``(cv2, "imread")``), wrapped to
    raise one until :func:`disable` (the engine imports no such library)."""
    global ENABLED, _installed
    if ENABLED:
        return
    if not _installed:
        sys.addaudithook(_hook)
        _installed = True
    for module, name in readers:
        _wrapped.append((module, name, getattr(module, name)))
        setattr(module, name, _audited(getattr(module, name)))
    ENABLED = True


def disable() -> None:
    """Stop tracing: the C++ readers are restored; the audit hook stays (it
    cannot be removed) but returns at once while no task is traced."""
    global ENABLED
    while _wrapped:
        module, name, original = _wrapped.pop()
        setattr(module, name, original)
    ENABLED = False


def _listable(files: Iterable[str], dataset: Mapping[str, Any] | None) -> frozenset[str]:
    """The folders a task may list: those holding a declared file, and below
    the dataset's root every folder above one (walking a declared subtree of
    the dataset lists them; their names are the declared files' own)."""
    root = _norm(str((dataset or {}).get("root") or "")).rstrip("/") if (dataset or {}).get("root") else None
    out = set()
    for f in files:
        d = os.path.dirname(f)
        out.add(d)
        while root and d.startswith(root + "/"):
            d = os.path.dirname(d)
            if d != root:
                out.add(d)
    return frozenset(out)


@contextlib.contextmanager
def tracing(spec: Any, out_dir: Path) -> Iterator[None]:
    """Record the reads of the task of ``spec`` outside its declared inputs
    while the block runs (one task at a time: ``--workers 0``)."""
    global _active
    roots, files = declared_reads(spec, out_dir)
    traced.append((spec.task_id, spec.stage_type))
    _active = _Active(spec.task_id, tuple(roots), frozenset(files), _listable(files, spec.dataset), set(), [])
    try:
        yield
    finally:
        _active = None
