"""The docs say what is true now: no file of the repository cites a folder of
the machine it was written on, docs/benchmarks.md stays a page of current
numbers whose tables are what benchmarks/results/*.json give, and every
link to a section of a doc page lands on a heading."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support.script_modules import ROOT, load_script

# Roots that only exist on some machine: a home, a mount, a scratch or work
# area. The look-behind keeps relative paths (workspace/data/x) and URLs out.
MACHINE_ROOT = re.compile(
    r"(?<![\w.~/-])(?:/(?:work|root|home|Users|mnt|media|scratch|srv|opt|data|private|var/tmp)/|[A-Za-z]:\\Users\\)"
)
# /tmp is a machine's scratch: a doc or manifest that cites it cites a run
# nobody else has. Scripts and tests may default to it (every POSIX machine has one).
TMP = re.compile(r"(?<![\w.~/-])/tmp/")
# ../shared/weights is the documented weights folder (README, "Weights"; the
# weights lookup falls back to it); nothing else of ../shared is documented.
SHARED = re.compile(r"\.\./shared/(?!weights\b)")

#: (file, exact text) that may stay, each an example whose point is an absolute path.
ALLOWED = {
    ("docs/engine.md", "FPGS_FLOW_PATH_MAP=/home/me/proj=/mnt/shared/proj"),  # the path map maps absolute prefixes
    ("fpgs_flow/engine/worker_paths.py", "/home/me/city=/mnt/city"),  # its docstring's example of the same
}
THIS_FILE = Path(__file__).resolve().relative_to(ROOT).as_posix()  # quotes ALLOWED above


def machine_paths(relative: str, text: str) -> list[str]:
    """``relative:line: match`` for each machine-specific path in ``text`` not in ALLOWED."""
    rules = [MACHINE_ROOT, SHARED] + ([] if relative.endswith(".py") else [TMP])
    hits = []
    for number, line in enumerate(text.splitlines(), 1):
        if any(relative in (f, THIS_FILE) and allowed in line for f, allowed in ALLOWED):
            continue
        for rule in rules:
            for m in rule.finditer(line):
                hits.append(f"{relative}:{number}: {line[m.start():m.start() + 60].strip()}")
    return hits


def repo_text_files() -> list[tuple[str, str]]:
    """Every tracked text file of the repository, as (path, text)."""
    out = subprocess.run(["git", "ls-files", "--cached", "-z"],
                         cwd=ROOT, capture_output=True, check=True).stdout
    files = []
    for name in sorted({n for n in out.decode().split("\0") if n}):
        path = ROOT / name
        if not path.is_file():
            continue  # deleted in the working tree
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary (png, ...)
        try:
            files.append((name, data.decode()))
        except UnicodeDecodeError:
            continue
    return files


def test_no_file_cites_a_machine_path():
    files = repo_text_files()
    assert any(name == "README.md" for name, _ in files) and any(name.endswith(".yaml") for name, _ in files)
    hits = [h for name, text in files for h in machine_paths(name, text)]
    assert not hits, "machine-specific paths (cite a command from a fresh clone instead):\n" + "\n".join(hits)


@pytest.mark.parametrize("line", [
    # split so that this file does not hold what it forbids
    "Run 7 (`python /wo" + "rk/runs/run7/run_timed.py`)",
    "measured in a fresh clone (/wo" + "rk/e2e_check2)",
    "FPGS_FLOW_WEIGHTS=/ro" + "ot/weights fpgs-flow run",
    "python benchmarks/bench_ingest.py --data /tmp/bench_data",
    "see ../sha" + "red/runs/latest",
    "cp C:" + "\\Users\\me\\scene.ply .",
])
def test_a_machine_path_in_a_doc_is_found(line):
    assert machine_paths("docs/new_page.md", f"intro\n{line}\n"), line
    assert machine_paths("docs/engine.md", line)  # the allow-list names exact text, not whole files


@pytest.mark.parametrize("line", [
    "FPGS_FLOW_WEIGHTS=../shared/weights fpgs-flow run pipeline.yaml",
    "fpgs-flow synth city --out workspace/data/city",
    "https://example.org/home/page and /usr/bin/time -v",
    "root: ../datasets/KITTI-360",
])
def test_relative_paths_and_urls_are_not_machine_paths(line):
    assert machine_paths("docs/new_page.md", line) == []


def test_tmp_is_a_default_in_scripts_only():
    assert machine_paths("benchmarks/bench_x.py", 'default=Path("/tmp/bench_x")') == []
    assert machine_paths("pipeline_x.yaml", "#   --out /tmp/bench_x")


def test_benchmarks_page_is_short():
    lines = (ROOT / "docs" / "benchmarks.md").read_text().splitlines()
    assert len(lines) < 300, f"docs/benchmarks.md has {len(lines)} lines: keep current numbers, history in benchmarks/results/"


def test_benchmark_tables_are_what_the_results_give():
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), "--check"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_every_result_record_has_a_command_and_no_machine_path():
    tables = load_script("benchmarks/tables.py")
    results = tables.load_results()
    assert {"sample_pipeline", "city_scale_runs", "stylize", "render"} <= set(results)
    for name, records in results.items():
        assert records, name
        for r in records:
            assert r["command"].strip() and isinstance(r["numbers"], dict) and r["numbers"], (name, r)
            assert r["date"] is None or re.fullmatch(r"\d{4}-\d\d-\d\d", r["date"]), (name, r["date"])
            assert r["commit"] is None or re.fullmatch(r"[0-9a-f]{7,40}", r["commit"]), (name, r["commit"])


@pytest.fixture
def page_copy(tmp_path):
    shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    shutil.copy(ROOT / "docs" / "benchmarks.md", tmp_path / "benchmarks.md")
    return tmp_path


def _tables(page_copy: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), "--page", str(page_copy / "benchmarks.md"),
                           "--results", str(page_copy / "results"), *extra], capture_output=True, text=True)


def test_check_fails_when_a_result_changes_and_a_rewrite_mends_it(page_copy):
    path = page_copy / "results" / "city_scale_runs.json"
    records = json.loads(path.read_text())
    records[-1]["numbers"]["wall_s"] += 60
    path.write_text(json.dumps(records))
    stale = _tables(page_copy, "--check")
    assert stale.returncode == 1 and "city_scale_runs" in stale.stderr, stale.stderr
    assert _tables(page_copy).returncode == 0
    assert "29 min 39 s" in (page_copy / "benchmarks.md").read_text()
    assert _tables(page_copy, "--check").returncode == 0


def test_a_broken_results_file_is_one_line_naming_it(page_copy):
    (page_copy / "results" / "stylize.json").write_text('[{"date": "2026-12-15", ')
    run = _tables(page_copy, "--check")
    assert run.returncode == 2 and "stylize.json" in run.stderr and len(run.stderr.strip().splitlines()) == 1, run.stderr
    (page_copy / "results" / "stylize.json").write_text('[{"date": null, "commit": null, "numbers": {}}]')
    run = _tables(page_copy, "--check")
    assert run.returncode == 2 and "record 0: missing command, machine" in run.stderr, run.stderr


def test_an_unknown_table_marker_is_named(page_copy):
    page = page_copy / "benchmarks.md"
    page.write_text(page.read_text() + "\n<!-- table:no_such_table -->\n<!-- /table -->\n")
    run = _tables(page_copy, "--check")
    assert run.returncode == 2 and "no_such_table" in run.stderr and "benchmarks.md:" in run.stderr, run.stderr


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(text: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in text.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"#{1,6} (.+)", line)
        if m:
            slug = _slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_every_link_to_a_doc_section_lands_on_a_heading():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        for target, anchor in re.findall(r"\]\(([\w./-]*\.md|)#([\w-]+)\)", page.read_text()):
            doc = (page.parent / target).resolve() if target else page
            if not doc.is_file() or anchor not in _anchors(doc.read_text()):
                broken.append(f"{page.relative_to(ROOT)}: {target}#{anchor}")
    assert not broken, "links to missing sections:\n" + "\n".join(broken)
