"""Typed artifact I/O: declared output kinds, ctx.load, the load-time kind
check, the worked example of docs/engine.md, and no stage building paths
into another stage's artifact."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from fpgs_flow.engine import Input, StageContext, get_kind, registry
from fpgs_flow.engine.config import PipelineError, load_pipeline
from fpgs_flow.engine.execute import run_pipeline
from support.doc_examples import example_in

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "engine.md"


def doc_example(name: str) -> str:
    return example_in(DOC, name)


def example_project(folder: Path, counts_ref: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "my_stages.py").write_text(doc_example("my_stages.py"))
    yaml = doc_example("pipeline.yaml")
    if counts_ref is not None:
        yaml = yaml.replace("{counts: counter}", "{counts: %s}" % counts_ref)
    (folder / "pipeline.yaml").write_text(yaml)
    return folder / "pipeline.yaml"


def top_json(p) -> dict:
    return json.loads(next((p.workspace / "artifacts" / "top").glob("*/*/top.json")).read_text())


def test_the_docs_example_runs_and_the_consumer_gets_the_typed_object(tmp_path: Path) -> None:
    p = load_pipeline(example_project(tmp_path / "whole"))
    assert run_pipeline(p).ok
    assert top_json(p) == {"word": "the", "of": 5}  # Counts.total: computed on the loaded object
    st = registry()["count_words"]
    assert dict(st.output_kinds) == {"counts.json": "word_counts", "summary.json": "json"}
    assert type(get_kind("word_counts").load(next((p.workspace / "artifacts" / "counter").glob("*/*/counts.json")))).__name__ == "Counts"
    # naming the output gives the same; a second run executes nothing
    q = load_pipeline(example_project(tmp_path / "named", "counter.counts.json"))
    assert run_pipeline(q).ok and top_json(q) == {"word": "the", "of": 5}
    again = run_pipeline(load_pipeline(tmp_path / "named" / "pipeline.yaml"))
    assert not again.ids("executed")


def test_kinds_are_not_part_of_the_key(tmp_path: Path) -> None:
    p = load_pipeline(example_project(tmp_path))
    res = run_pipeline(p)
    assert res.ok
    meta = json.loads(next((p.workspace / "artifacts" / "top").glob("*/*/_meta.json")).read_text())
    assert set(meta["identity"]) == {"stage_type", "version", "params", "partition", "upstream", "external", "dataset"}
    assert "word_counts" not in json.dumps(meta["identity"])


def test_a_kind_mismatch_is_a_one_line_located_error(tmp_path: Path) -> None:
    path = example_project(tmp_path, "counter.summary.json")
    with pytest.raises(PipelineError) as e:
        load_pipeline(path)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg == f"{path}:8: stages[1].inputs.counts: expects a word_counts artifact, counter.summary.json is json"


def test_a_builtin_mismatch_and_a_whole_artifact_without_the_kind(tmp_path: Path) -> None:
    (tmp_path / "pipeline.yaml").write_text(
        "stages:\n"
        "  - {name: ingest, uses: ingest}\n"
        "  - {name: partition, uses: partition, inputs: {manifest: ingest.manifest}}\n"
        "  - name: merge\n"
        "    uses: merge\n"
        "    inputs: {blocks: partition.blocks, stores: partition.blocks.png}\n")
    with pytest.raises(PipelineError, match=r"pipeline.yaml:6: stages\[2\].inputs.stores: expects a gaussians "
                                            r"artifact, partition.blocks.png is image$"):
        load_pipeline(tmp_path / "pipeline.yaml")
    (tmp_path / "pipeline.yaml").write_text(
        "stages:\n"
        "  - {name: ingest, uses: ingest}\n"
        "  - name: render\n"
        "    uses: render\n"
        "    inputs: {store: ingest, manifest: ingest}\n")
    with pytest.raises(PipelineError, match=r"stages\[1\].inputs.store: expects a gaussians artifact, ingest has no "
                                            r"gaussians output \(outputs: manifest \(manifest\)\)"):
        load_pipeline(tmp_path / "pipeline.yaml")


def test_a_hand_built_context_resolves_an_artifact_folder_and_merged_inputs(tmp_path: Path) -> None:
    """ctx.load on an input merged over partitions gives label -> object; a
    context built by hand given artifact folders finds the output of the kind."""
    for b in ("b000", "b001"):
        art = tmp_path / b
        (art / "views").mkdir(parents=True)
        (art / "metrics.json").write_text(json.dumps({"block": b}))
    ctx = StageContext(stage_name="t", params=None, out_dir=tmp_path / "out", partition={},  # type: ignore[arg-type]
                       inputs={"ev": {"block=b000": tmp_path / "b000", "block=b001": tmp_path / "b001"}},
                       input_kinds={"ev": "evaluation"})
    assert ctx.load("ev") == {"block=b000": {"block": "b000"}, "block=b001": {"block": "b001"}}
    assert Input("gaussians", required=False).required is False


STAGES = ROOT / "stages"
INPUT_CALLS = {"single_input", "inputs_by", "path"}


def _input_expr(node: ast.AST, tainted: set[str]) -> bool:
    """Whether ``node`` is (a path taken from) a stage input: ctx.inputs[...],
    ctx.inputs.get(...), ctx.single_input/inputs_by/path(...), or a name bound to one."""
    if isinstance(node, ast.Name):
        return node.id in tainted
    if isinstance(node, ast.Subscript):
        return _input_expr(node.value, tainted) or (isinstance(node.value, ast.Attribute) and node.value.attr == "inputs")
    if isinstance(node, ast.Call):
        f = node.func
        if isinstance(f, ast.Attribute):
            if f.attr in INPUT_CALLS and isinstance(f.value, ast.Name) and f.value.id == "ctx":
                return True
            if f.attr == "get" and isinstance(f.value, ast.Attribute) and f.value.attr == "inputs":
                return True
        if isinstance(f, ast.Name) and f.id == "Path":
            return any(_input_expr(a, tainted) for a in node.args)
    return False


def path_building(source: str) -> list[int]:
    """Lines of ``source`` that join a path onto an input's path (``x / "file"``)."""
    tree = ast.parse(source)
    tainted: set[str] = set()
    for node in ast.walk(tree):  # names bound to an input's path, anywhere in the module
        if isinstance(node, ast.Assign) and _input_expr(node.value, tainted):
            tainted |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        if isinstance(node, ast.For) and _input_expr(node.iter, tainted) and isinstance(node.target, ast.Name):
            tainted.add(node.target.id)
    return sorted(n.lineno for n in ast.walk(tree)
                  if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div) and _input_expr(n.left, tainted))


def test_the_checker_finds_path_building() -> None:
    bad = ("def f(ctx):\n    m = ctx.inputs['manifest']\n    a = m / 'frames.parquet'\n"
           "    b = ctx.single_input('x') / 'y'\n    c = Path(ctx.inputs.get('z')) / 'w'\n")
    assert path_building(bad) == [3, 4, 5]
    assert path_building("def f(ctx):\n    m = ctx.load('manifest')\n    return ctx.output('a') / 'b'\n") == []


@pytest.mark.parametrize("module", sorted(p.name for p in STAGES.glob("*.py")))
def test_no_stage_builds_a_path_into_an_input_artifact(module: str) -> None:
    lines = path_building((STAGES / module).read_text())
    assert not lines, f"stages/{module}: lines {lines} join a path onto an input's; use ctx.load / ctx.path"
