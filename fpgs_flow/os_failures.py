"""Operating-system errors in plain words, and writes that fail with them
(the workspace that cannot be written, how a failed task is worded).

A full disk, a read-only mount or a missing permission should reach the user
as one line naming the path ("no space left on device while writing PATH"),
not as errno soup or, for torch's zip writer, ``unexpected pos 576 vs 534``.
No heavy imports here: the engine and the CLI use this module too."""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# errors that only writing causes: a path given by the writer is the one to name
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS})
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
LOW_SPACE_BYTES = 1 << 20  # below this, a failed write is taken for a full disk

_PLAIN = {
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
}


def plain_cause(code: int | None) -> str:
    """The cause of an errno in a few lower-case words."""
    if code in FULL_ERRNOS:
        return "no space left on device"
    if code in _PLAIN:
        return _PLAIN[code]
    text = os.strerror(code) if code is not None else "unknown error"
    return text[:1].lower() + text[1:]


#: the text of numpy's OSError for a short write (ndarray.tofile), which has no errno
_SHORT_WRITE = re.compile(r"^(\d+) requested and (\d+) written$")


def _short_write(exc: OSError) -> re.Match | None:
    return _SHORT_WRITE.match(str(exc.args[0])) if exc.args else None


def _where(exc: OSError) -> str | None:
    # two-path calls (symlink, rename) fail on their destination: name that one
    path = exc.filename2 if exc.filename2 is not None else exc.filename
    return None if path is None else os.fsdecode(path)


def os_error_message(exc: OSError) -> str | None:
    """One line for an OSError with an errno, or None where the exception's
    own text is the message (no errno, or a missing file: those already say
    what is missing)."""
    code = exc.errno
    where = _where(exc)
    short = _short_write(exc) if code is None else None
    if short:  # numpy's tofile on a full disk: no errno, only the counts
        return (f"no space left on device? only {short[2]} of {short[1]} items were written"
                + (f" while writing {where}" if where else ""))
    if code is None or code == errno.ENOENT:
        return None
    if code in FULL_ERRNOS:
        return "no space left on device" + (f" while writing {where}" if where else "")
    if code in _PLAIN:
        return _PLAIN[code] + (f": {where}" if where else "")
    cause = plain_cause(code) if not exc.strerror else exc.strerror[:1].lower() + exc.strerror[1:]
    if exc.filename is not None and exc.filename2 is not None:
        return f"{cause}: {os.fsdecode(exc.filename)} -> {os.fsdecode(exc.filename2)}"
    return cause + (f": {where}" if where else "")


class WorkspaceNotWritable(OSError):
    """The workspace (its folder or lock file) cannot be created or written.
    An OSError, so that callers catching those still do; keeps the errno."""

    def __init__(self, workspace: str | Path, cause: OSError):
        super().__init__(cause.errno, cause.strerror, cause.filename)
        self.workspace = Path(workspace)
        self.message = f"cannot write the workspace {self.workspace}: {plain_cause(cause.errno)}"

    def __str__(self) -> str:
        return self.message


def plain_os_message(exc: BaseException) -> str | None:
    """An OS error in plain words naming the path, or None where the
    exception's own text says it better (not an OSError, a missing file)."""
    if isinstance(exc, WorkspaceNotWritable):
        return exc.message
    return os_error_message(exc) if isinstance(exc, OSError) else None


def describe_error(exc: BaseException) -> str:
    """One line for a task's exception: OS errors in plain words naming the
    path ("no space left on device while writing PATH"), anything else as
    ``Type: message``."""
    return plain_os_message(exc) or f"{type(exc).__name__}: {exc}"


def with_path(exc: BaseException, path: str | Path) -> BaseException:
    """Name ``path`` in a write error that names no file (``f.write`` on a
    full disk, zarr's stores) so that the user learns where it happened."""
    if isinstance(exc, OSError) and exc.filename is None and (exc.errno in WRITE_ERRNOS or _short_write(exc)):
        exc.filename = str(path)
    return exc


@contextlib.contextmanager
def writing(path: str | Path) -> Iterator[None]:
    """Within this block, write errors without a file name name ``path``."""
    try:
        yield
    except OSError as exc:
        with_path(exc, path)
        raise


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def disk_full(path: str | Path) -> bool:
    """Whether the file system holding ``path`` (or its nearest existing
    parent) has next to no space left."""
    try:
        return shutil.disk_usage(_nearest_existing(Path(path))).free < LOW_SPACE_BYTES
    except OSError:
        return False


def unwritable_message(path: str | Path) -> str:
    """Why writing ``path`` failed, for writers that only say that it did
    (cv2.imwrite returns False): read-only, forbidden or full."""
    p = _nearest_existing(Path(path).parent)
    with contextlib.suppress(OSError):
        if os.statvfs(p).f_flag & os.ST_RDONLY:
            return f"read-only file system: {path}"
    if not os.access(p, os.W_OK):
        return f"permission denied: {path}"
    if disk_full(p):
        return f"no space left on device while writing {path}"
    return f"could not write {path}"


_OPEN_FAILED = re.compile(r"open file failed with strerror: (.+)$", re.MULTILINE)
_NO_PARENT = re.compile(r"Parent directory (.+) does not exist")
_ERRNO_OF = {os.strerror(c): c for c in sorted(errno.errorcode)}


def _torch_os_error(exc: RuntimeError, path: Path) -> tuple[OSError | None, bool]:
    """The OSError behind a RuntimeError of torch's file writer, and whether
    the file had been opened (so that a partial file is left)."""
    msg = str(exc)
    m = _OPEN_FAILED.search(msg)
    if m:
        code = _ERRNO_OF.get(m.group(1).strip(), errno.EIO)
        return OSError(code, os.strerror(code), str(path)), False
    m = _NO_PARENT.search(msg)
    if m:
        return FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), m.group(1)), False
    if "unexpected pos" in msg or "file write failed" in msg or disk_full(path):
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)), True
    return None, True


def torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a file; a failure removes the partial file, and the
    writer's RuntimeErrors become the OSError they stand for (a full disk:
    ENOSPC naming ``path``; a read-only folder: EROFS)."""
    import torch

    path = Path(path)
    try:
        torch.save(obj, str(path))
    except BaseException as exc:
        err, opened = _torch_os_error(exc, path) if isinstance(exc, RuntimeError) else (None, True)
        if opened:  # a half-written file would look like a checkpoint
            with contextlib.suppress(OSError):
                if path.is_file():
                    path.unlink()
        if err is not None:
            raise err from exc
        if isinstance(exc, OSError):
            with_path(exc, path)
        raise
