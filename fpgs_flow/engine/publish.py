"""``publish:``: stable paths that point at a run's artifacts."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import string
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .pipeline_model import InputRef, PublishRule
from .write_paths import path_problem, publish_path
from .task_states import TaskStatus
from .yamlsource import located_error, shown

if TYPE_CHECKING:
    from .execute import RunResult
    from .pipeline_model import Pipeline, ResolvedStage
    from .plan import Planner

log = logging.getLogger("fpgs_flow.engine")

_FIELD = re.compile(r"[a-z][a-z0-9]*")  # a dimension's name (see partitions)


def template_fields(destination: str) -> list[str]:
    """The ``{dimension}`` fields of a ``publish:`` destination, in order.
    A field is a bare dimension name: a format spec, conversion, index or
    attribute (``{style:>9999999999}``, ``{style!r}``, ``{0}``) or an unpaired
    brace is a ValueError, so filling a destination never does more than
    put a name in."""
    try:
        parsed = list(string.Formatter().parse(destination))
    except ValueError as exc:
        raise ValueError(f"{exc} (a literal brace is written {{{{ or }}}})") from None
    fields: list[str] = []
    for _, name, spec, conversion in parsed:
        if name is None:
            continue
        if not _FIELD.fullmatch(name) or spec or conversion:
            written = "{" + name + (f"!{conversion}" if conversion else "") + (f":{spec}" if spec else "") + "}"
            raise ValueError(f"field {shown(written)} must be a bare"
                             " partition dimension such as {style}, without a format")
        fields.append(name)
    return fields


def publish_rules(written: Mapping[str, str], outside_ok: bool, resolved: Mapping[str, ResolvedStage], base: Path,
                  cfg_path: Path, lines: Mapping[tuple, int]) -> list[PublishRule]:
    """The pipeline's ``publish:`` (destination -> "stage.output") checked
    against its resolved stages; a problem is one line at its destination."""
    rules: list[PublishRule] = []
    for dest, ref in written.items():
        try:
            rules.append(_rule(dest, ref, outside_ok, resolved, base))
        except ValueError as exc:
            raise located_error(cfg_path, lines, ("publish", dest), str(exc)) from None
    return rules


def _rule(dest: str, ref: str, outside_ok: bool, resolved: Mapping[str, ResolvedStage], base: Path) -> PublishRule:
    st_name, _, out = ref.partition(".")
    if st_name not in resolved:
        raise ValueError(f"refers to unknown stage {shown(st_name)}")
    st = resolved[st_name]
    if out and out not in st.type.outputs:
        raise ValueError(f"stage {st_name!r} has no output {shown(out)}; outputs: {', '.join(st.type.outputs)}")
    fields = set(template_fields(dest))  # bare {dimension} fields only: a format spec could ask for gigabytes
    problem = path_problem(dest)
    if problem:
        raise ValueError(problem)
    if not fields <= set(st.dims):
        raise ValueError(f"fields {sorted(fields - set(st.dims))} are not partition dimensions of {st_name!r} ({', '.join(st.dims) or 'none'})")
    if set(st.dims) - fields:
        raise ValueError(f"{st_name!r} is partitioned by {', '.join(st.dims)}: the destination needs a {{{sorted(set(st.dims) - fields)[0]}}} field")
    # partition values are one folder name each (checked at load): each {field} set to 'x' checks every value
    publish_path(base, dest.format(**{f: "x" for f in fields}), outside_ok)
    return PublishRule(destination=dest, source=InputRef(stage=st_name, output=out or None))


def fill_template(destination: str, partition: Mapping[str, str]) -> str:
    """``destination`` with each ``{dimension}`` field set to its value in
    ``partition`` (checked by :func:`template_fields`)."""
    return destination.format(**{f: partition[f] for f in template_fields(destination)})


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
                dest = publish_path(base, fill_template(rule.destination, t.partition), p.publish_outside_project)
            except (ValueError, KeyError) as exc:
                log.warning("publish: %s; not published", exc)
                continue
            if p.remote is not None:  # nothing to link to on this disk: a copy, fetched once per artifact
                copied = _copy_down(planner.store.valid(t.stage, t.label, t.key), t.artifact_dir, rule.source.output, dest)
                if copied is not None:
                    out[str(dest)] = copied
                continue
            if not os.path.lexists(target):  # an optional output the task left out (a disabled video)
                if dest.is_symlink() and _made_by_publish(dest, p.workspace):
                    dest.unlink()  # not left pointing at an older run's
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


#: beside a destination copied from an object-store workspace: the URL it was copied from
COPIED_FROM = ".{name}.published-from"


def _copy_down(meta: dict | None, artifact: Any, output: str | None, dest: Path) -> Any:
    """Copy a committed artifact's output (a file or a folder) to ``dest``,
    through a sibling replaced at once; the source URL, or None when the
    task left that optional output out or ``dest`` is the user's."""
    from . import objectstore as obj

    if meta is None:
        return None
    files = meta.get("outputs_files") or {}
    if output and not any(f == output or f.startswith(output + "/") for f in files):
        return None
    src = artifact / meta["attempt"] / output if output else artifact / meta["attempt"]
    marker = dest.with_name(COPIED_FROM.format(name=dest.name))
    if os.path.lexists(dest) and not marker.is_file():
        log.warning("publish: %s exists and was not published by fpgs-flow; left as it is", dest)
        return None
    if marker.is_file() and marker.read_text() == src.url and os.path.lexists(dest):
        return src  # this very artifact is there already
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.copy-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    inside = [f for f in files if not output or f == output or f.startswith(output + "/")]
    for rel in inside:
        sub = rel[len(output):].lstrip("/") if output else rel
        obj.download_file(artifact / meta["attempt"] / rel, tmp / sub if sub else tmp)
    if os.path.isdir(dest) and not os.path.islink(dest):
        shutil.rmtree(dest)
    os.replace(tmp, dest)
    marker.write_text(src.url)
    return src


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
