"""Hostile pipeline files (issue 37, items 6 and 10): each case is an exact
edit of the sample pipeline.yaml (or of its dataset manifest), and `plan`
or `run` answers it with exit code 2 and one line naming the file, the
line and the field, fast, without a traceback and before anything runs."""

from __future__ import annotations

import math
import re
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fpgs_flow.engine import config, yamlsource
from fpgs_flow.engine.config import MAX_STAGES, PipelineError, load_pipeline
from fpgs_flow.engine.discovery import load_stage_types
from fpgs_flow.engine.partitions import plan_dimensions
from support.model_fields import leaf_types, nested_models
from support.sample_projects import sample_pipeline

#: generous for a noisy shared machine; the checks themselves take milliseconds
FAST_S = 5.0


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    """The repository's pipeline on a tiny manifest; returns the pipeline file."""
    return sample_pipeline(tmp_path)


def _edit(f: Path, old: str, new: str) -> Path:
    text = f.read_text()
    assert text.count(old) == 1, old
    f.write_text(text.replace(old, new))
    return f


def _cli(*args: str) -> tuple[int, str, float]:
    from fpgs_flow.cli.app import app

    t0 = time.perf_counter()
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.output.strip(), time.perf_counter() - t0


def _one_line(f: Path, field: str | None, message: str, command: str = "plan") -> str:
    """Run ``command`` on ``f``: exit 2, one line ``error: F:LINE: FIELD: ...``
    holding ``message``, in well under FAST_S; returns the line."""
    code, out, seconds = _cli(command, str(f), *(["--no-progress"] if command == "run" else []))
    assert code == 2, out
    assert "Traceback" not in out and len(out.splitlines()) == 1, out
    assert len(out) < 1000, out  # long values are quoted cut short
    assert seconds < FAST_S, seconds
    head = rf"error: {re.escape(str(f))}" + (rf":\d+: {re.escape(field)}\S*: " if field else r"(:\d+)?: ")
    assert re.match(head, out), out
    assert message in out, out
    return out


def _line_of(out: str) -> int:
    return int(out.split(":")[2])


# ---------------------------------------------------------------------------
# tracebacks that were


@pytest.mark.parametrize(("written", "message"), [
    ("~nosuchuser/ws", "'~nosuchuser' is no user's home folder"),
    ('"ws\\0x"', "holds the control character U+0000"),
    ('"ws/' + "w/" * 200 + 'x"', "folders deep"),
    ("w/" + "n" * 300, "cannot be used: File name too long"),  # the OS's own message
])
def test_bad_workspace_is_one_line(sample, written, message):
    f = _edit(sample, "workspace: workspace/run\n", f"workspace: {written}\n")
    out = _one_line(f, "workspace", message)
    assert f.read_text().splitlines()[_line_of(out) - 1].startswith("workspace:")
    assert not (sample.parent / "ws").exists()


@pytest.mark.parametrize(("key", "message"), [
    ("'outputs/{.ply'", "expected '}' before end of string"),
    ("'outputs/{style:>99999999999}.ply'", "field '{style:>99999999999}' must be a bare partition dimension"),
    ("'outputs/{style!r}.ply'", "must be a bare partition dimension"),
    ("'outputs/{0}.ply'", "must be a bare partition dimension"),
    ("'outputs/}{style}.ply'", "Single '}'"),
])
def test_publish_key_template_is_one_line(sample, key, message):
    f = _edit(sample, "  outputs/stylized_{style}.ply: stylize.scene.ply\n", f"  {key}: stylize.scene.ply\n")
    out = _one_line(f, "publish.", message)
    assert "stylize.scene.ply" in f.read_text().splitlines()[_line_of(out) - 1]


def test_publish_destination_fills_bare_fields_only():
    from fpgs_flow.engine.publish import fill_template, template_fields

    assert template_fields("out/{sequence}_{style}.ply") == ["sequence", "style"]
    assert fill_template("out/{{lit}}/{style}.ply", {"style": "x", "block": "b"}) == "out/{lit}/x.ply"
    with pytest.raises(ValueError, match="bare partition dimension"):
        fill_template("out/{style:>99999999999}.ply", {"style": "x"})


@pytest.mark.parametrize("name", ["''", "'.rel'", "'..up'", "'a..b'", "'my-stages'", "'a/b'"])
def test_bad_plugin_name_is_one_line(sample, name):
    f = _edit(sample, "\nstages:\n", f"\nplugins: [{name}]\nstages:\n")
    out = _one_line(f, "plugins[0]", "is not a module name")
    assert f.read_text().splitlines()[_line_of(out) - 1].startswith("plugins:")


def test_plugin_with_a_syntax_error_is_one_line(sample):
    (sample.parent / "broken_stages.py").write_text("def f(:\n")
    f = _edit(sample, "\nstages:\n", "\nplugins: [broken_stages]\nstages:\n")
    _one_line(f, "plugins", "broken_stages.py:1)")


def test_discovery_refuses_relative_and_empty_names():
    for name in ("", ".rel"):
        with pytest.raises(ImportError, match="not an absolute module name"):
            load_stage_types([name])


def _chain(n: int, *, cycle: bool = False, reverse: bool = False) -> str:
    """``n`` index_scene stages, each reading the store of the one before
    (the first the last's when ``cycle``); listed last-first when ``reverse``."""
    rows = [] if cycle else ["  - {name: i, uses: ingest}\n", "  - {name: s0, uses: import_scene, inputs: {manifest: i}}\n"]
    first = 0 if cycle else 1
    last = n if cycle else n - 1  # n stages in all
    rows += [f"  - {{name: s{k}, uses: index_scene, inputs: {{store: s{(k - 1) % n}}}}}\n" for k in range(first, last)]
    return "workspace: ws\nstages:\n" + "".join(reversed(rows) if reverse else rows)


@pytest.mark.parametrize("n", [1000, 1500])
@pytest.mark.parametrize("cycle", [False, True])
def test_thousands_of_stages_are_one_line(tmp_path, n, cycle):
    f = tmp_path / "pipeline.yaml"
    f.write_text(_chain(n, cycle=cycle, reverse=True))
    out = _one_line(f, "stages", f"{n:,} stages; a pipeline may have at most {MAX_STAGES}")
    assert _line_of(out) == 2


def test_more_stages_than_a_file_may_hold_values_are_refused_as_it_is_read(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_text(_chain(3000, cycle=True))  # 10 values a stage
    _one_line(f, "stages[", f"more than {yamlsource.MAX_NODES:,} values")


def test_cycle_and_chain_at_the_bound_need_no_recursion(tmp_path):
    f = tmp_path / "pipeline.yaml"
    f.write_text(_chain(MAX_STAGES, cycle=True))
    out = _one_line(f, "stages[0].inputs", "cycle: s0 -> s499 -> s498")
    assert "(500 stages)" in out
    # a chain written last stage first: the order is found without recursing along it
    f.write_text(_chain(MAX_STAGES, reverse=True))
    p = load_pipeline(f)
    stages = {s.name: s for s in p.stages}
    depth, frame = 0, sys._getframe()
    while frame is not None:
        depth, frame = depth + 1, frame.f_back
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(depth + 50)  # far fewer frames than the chain has stages
    try:
        order = config._topological_order(stages, f, {})
    finally:
        sys.setrecursionlimit(limit)
    assert [s.name for s in order][:3] == ["i", "s0", "s1"] and order[-1].name == f"s{MAX_STAGES - 2}"


# ---------------------------------------------------------------------------
# partition values (style and sequence names) that cannot name a folder


BAD_NAMES = [
    ("'a/b'", "holds '/'"),
    ("'a\\b'", "holds '\\\\'"),
    ("'..'", "is not a folder name"),
    ("'.'", "is not a folder name"),
    ("'a,b'", "holds ','"),
    ("'a=b'", "holds '='"),
    ('"a\\tb"', "holds '\\t'"),
    ('"a\\u200fb"', "holds '\\u200f'"),
    ("'" + "x" * 101 + "'", "is longer than 100 bytes"),
]


@pytest.mark.parametrize(("name", "message"), BAD_NAMES, ids=[m for _, m in BAD_NAMES])
def test_bad_style_name_is_refused_before_anything_runs(sample, name, message):
    f = _edit(sample, "\nstages:\n", f"\nstyles: {{{name}: ds/refs/sunset.png}}\nstages:\n")
    out = _one_line(f, "styles.", message, command="run")
    assert f.read_text().splitlines()[_line_of(out) - 1].startswith("styles:")
    assert not (sample.parent / "workspace").exists()  # nothing ran, nothing was written


def test_nul_in_a_style_name_is_refused_as_the_file_is_read(sample):
    f = _edit(sample, "\nstages:\n", '\nstyles: {"a\\0b": ds/refs/sunset.png}\nstages:\n')
    _one_line(f, "styles", "holds the control character U+0000", command="run")
    assert not (sample.parent / "workspace").exists()


def test_bad_names_in_the_dataset_manifest_name_it(sample):
    manifest = sample.parent / "manifest.yaml"
    _edit(manifest, "sequences: ['0']", "sequences: ['0', 'a/b']")
    out = _one_line(sample, "dataset", f"{manifest}: sequence value 'a/b' holds '/'")
    assert _line_of(out) == sample.read_text().splitlines().index("dataset: manifest.yaml") + 1
    _edit(manifest, "sequences: ['0', 'a/b']", "sequences: ['0']")
    _edit(manifest, "  sunset: refs/sunset.png", "  '..': refs/sunset.png")
    _one_line(sample, "dataset", f"{manifest}: style value '..' is not a folder name")


def test_bad_name_from_the_command_line(sample):
    ref = sample.parent / "ds" / "refs" / "dusk,late.png"
    ref.write_bytes(b"x")
    with pytest.raises(PipelineError, match=r"the command line's style values: style value 'dusk,late' holds ','"):
        load_pipeline(sample, {"style": [str(ref)]})


def test_values_a_stage_publishes_follow_the_same_rule():
    from fpgs_flow.engine.artifacts import partition_label
    from fpgs_flow.errors import UserInputError

    assert partition_label({"style": "x", "block": "b000"}) == "block=b000,style=x"
    for bad, message in [("b,1", "holds ','"), ("a=b", "holds '='"), ("..", "is not a folder name"), ("a\nb", "holds '\\n'")]:
        with pytest.raises(UserInputError, match=re.escape(message)):
            partition_label({"block": bad})


def test_good_names_still_load(sample):
    _edit(sample, "\nstages:\n", "\nstyles: {sunset-2: ds/refs/sunset.png, 'été 1': ds/refs/sunset.png}\nstages:\n")
    assert sorted(load_pipeline(sample).partition_values["style"]) == ["sunset-2", "été 1"]


# ---------------------------------------------------------------------------
# floats: finite only


@pytest.mark.parametrize("value", [".inf", "-.inf", ".nan", "1.0e+400"])
def test_no_workers_timeout_must_be_finite(sample, value):
    f = _edit(sample, "  retries: 0\n", f"  retries: 0\n  no_workers_timeout: {value}\n")
    _one_line(f, "scheduler.no_workers_timeout", "finite number")


def test_every_float_of_the_pipeline_schema_refuses_non_finite_values():
    load_stage_types()
    schema = config.pipeline_schema(plan_dimensions())
    floats = [(m, name) for m in nested_models(schema) for name, f in m.model_fields.items() if float in leaf_types(f.annotation)]
    assert (config.SchedulerConfig, "no_workers_timeout") in floats
    for model, name in floats:
        for bad in (math.inf, -math.inf, math.nan):
            with pytest.raises(ValueError, match="finite number"):
                model.model_validate({name: bad})


# ---------------------------------------------------------------------------
# slow files: bounded, refused at once


def test_huge_files_are_refused_by_their_size(sample):
    text = sample.read_text()
    for name, tail in [("comments", ("#" + "x" * 99 + "\n") * 500_000),  # 50 MB of comments
                       ("list5", "junk:\n" + "  - 1\n" * 840_000),  # 5 MB list under an unknown key
                       ("list50", "junk:\n" + "  - 1\n" * 8_400_000)]:  # 50 MB
        f = sample.with_name(f"{name}.yaml")
        f.write_text(text + tail)
        _one_line(f, None, f"bytes: a pipeline or manifest may be at most {yamlsource.MAX_FILE_BYTES:,} bytes")
        f.unlink()


def test_a_device_is_read_no_further_than_the_bound():
    code, out, seconds = _cli("plan", "/dev/zero")
    assert code == 2 and out == "error: /dev/zero: more than 1,048,576 bytes: a pipeline or manifest may be at most 1,048,576 bytes"


def test_too_many_values_are_refused_as_they_are_read(sample):
    n = yamlsource.MAX_NODES + 10  # under the size bound, written as a flow list
    f = _edit(sample, "\nstages:\n", "\njunk: [" + ",".join(["1"] * n) + "]\nstages:\n")
    assert f.stat().st_size < yamlsource.MAX_FILE_BYTES
    out = _one_line(f, "junk[", f"more than {yamlsource.MAX_NODES:,} values")
    assert f.read_text().splitlines()[_line_of(out) - 1].startswith("junk:")


def test_megabyte_path_is_refused_quickly_and_quoted_short(sample):
    f = _edit(sample, "workspace: workspace/run\n", "workspace: " + "w/" * 500_000 + "w\n")
    out = _one_line(f, "workspace", "a value of 1,000,001 characters ('w/w/w/")
    assert "...); at most 10,000" in out and len(out) < 300


def test_long_values_are_quoted_short_in_errors(sample):
    f = _edit(sample, "    uses: partition\n", "    uses: " + "p" * 5000 + "\n")
    out = _one_line(f, "stages[1].uses", "unknown stage type 'ppppp")
    assert "ppp...;" in out
    f = _edit(f, "    uses: " + "p" * 5000 + "\n", "    uses: partition\n    " + "k" * 1000 + ": 1\n")  # YAML keys: at most 1024
    _one_line(f, "stages[1]." + "'" + "k" * 79 + "...", "unknown key")
    f = _edit(f, "    " + "k" * 1000 + ": 1\n", "    partition: " + "x" * 5000 + "\n")
    _one_line(f, "stages[1].partition", "'xxxxx")


def test_deep_nesting_is_refused_at_its_line(sample):
    f = _edit(sample, "\nstages:\n", "\njunk: " + "[" * 100_000 + "]" * 100_000 + "\nstages:\n")
    # our bound names the field; PyYAML >= 6.0.5 refuses first, at the line only
    line = _one_line(f, "", "nested too deeply")
    assert "junk[0]" in line or re.search(r":\d+: invalid YAML: nested too deeply", line)


def test_control_characters_anywhere_are_refused(sample):
    f = _edit(sample, "    params: {grid: [2, 2]}\n", '    params: {grid: [2, 2], up: "\\x1b[31m"}\n')
    _one_line(f, "stages[1].params.up", "holds the control character U+001B")


# ---------------------------------------------------------------------------
# YAML 1.1's surprises


def test_sexagesimal_iterations_are_refused(sample):
    f = _edit(sample, "params: {iterations: 800,", "params: {iterations: 1:30,")
    _one_line(f, "stages[2].params.iterations", "Input should be a valid integer")


def test_yes_no_on_off_are_words_not_booleans(sample):
    f = _edit(sample, "params: {iterations: 800,", "params: {iterations: 800, crop_points_to_block: yes,")
    _one_line(f, "stages[2].params.crop_points_to_block", "Input should be a valid boolean")
    _edit(f, "crop_points_to_block: yes,", "crop_points_to_block: false,")
    assert load_pipeline(f).stage("reconstruct").params.crop_points_to_block is False


def test_plain_scalars_resolve_as_yaml_1_2_core(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text("a: 1:30\nb: 010\nc: [yes, no, on, off, y, n]\nd: 2024-01-01\ne: =\nf: 4:43\n"
                 "g: [true, False, 1_000, 0x1f, 0b11, -7, 1.5, .inf, 1e5, ~, null]\n")
    data, _ = yamlsource.load_yaml_with_lines(f)
    assert data["a"] == "1:30" and data["b"] == "010" and data["d"] == "2024-01-01" and data["e"] == "=" and data["f"] == "4:43"
    assert data["c"] == ["yes", "no", "on", "off", "y", "n"]
    assert data["g"][:7] == [True, False, 1000, 31, 3, -7, 1.5] and data["g"][7] == math.inf
    assert data["g"][8:] == ["1e5", None, None]


def test_stage_name_length_is_bounded(sample):
    f = _edit(sample, "  - name: partition\n", "  - name: " + "p" * 101 + "\n")
    _one_line(f, "stages[1].name", "at most 100 characters")
