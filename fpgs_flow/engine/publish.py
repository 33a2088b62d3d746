"""``publish:``: stable paths that point at a run's artifacts."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from .paths import publish_path
from .states import TaskStatus

if TYPE_CHECKING:
    from .execute import RunResult
    from .model import Pipeline
    from .plan import Planner

log = logging.getLogger("fpgs_flow.engine")


def publish_results(p: Pipeline, planner: Planner, result: RunResult) -> dict[str, Path]:
    """Point each ``publish:`` destination at its artifact (a relative
    symbolic link, replaced atomically) for every task that has one."""
    out: dict[str, Path] = {}
    base = p.path.parent
    for rule in p.publish:
        for t in planner.tasks.get(rule.source.stage, []):
            status = result.statuses.get(t.id)
            if status is None or not TaskStatus(status).has_artifact:
                continue
            target = t.artifact_dir / rule.source.output if rule.source.output else t.artifact_dir
            try:  # checked at load too; here with the real partition values
                dest = publish_path(base, rule.destination.format(**t.partition), p.publish_outside_project)
            except ValueError as exc:
                log.warning("publish: %s; not published", exc)
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists() and not dest.is_symlink():
                log.warning("publish: %s exists and is not a link; left as it is", dest)
                continue
            if dest.is_symlink() and not _made_by_publish(dest, p.workspace):
                log.warning("publish: %s is a link that does not point into the workspace; left as it is", dest)
                continue
            _link(os.path.relpath(target, dest.parent), dest)
            out[str(dest)] = target
    return out


def _link(target: str, dest: Path) -> None:
    """Make ``dest`` a symbolic link to ``target``, atomically through a hidden
    sibling. A failure leaves no sibling behind and names ``dest`` (the path
    the user wrote), not the sibling."""
    tmp = dest.with_name(f".{dest.name}.link-{os.getpid()}")
    try:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(target, tmp)
        os.replace(tmp, dest)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OSError(exc.errno, exc.strerror, str(dest)) from exc


def _made_by_publish(link: Path, workspace: Path) -> bool:
    """A link that publish made points into the workspace's artifacts (even
    when that artifact has since been cleaned); any other link is the user's."""
    pointed = Path(os.path.normpath(link.parent / os.readlink(link)))
    return pointed.is_relative_to(Path(workspace) / "artifacts")
