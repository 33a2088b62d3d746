"""batch-stylize growing in both directions (issue 34, Must show "Batch"):
2 sequences x 3 styles through the stages of pipeline_drive.yaml (4D
reconstruction, semantic field, stylize, render_frames, augmented KITTI-360
frames and trees), then a 4th style, then a 3rd sequence. Each growth step
executes only the new style's or the new sequence's tasks; the counts come
from the run record and are printed (`pytest -s`) for docs/dynamic.md."""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from support.drive_pipelines import drive_head, semantic_stylize

WEIGHTS = Path(__file__).resolve().parents[3] / "shared" / "weights"
SEQS = [f"2013_05_28_drive_{i:04d}_sync" for i in (0, 2, 3)]
STYLES = ("sunset", "winter", "night")

# pipeline_drive.yaml's stages, with the tiny drive's short schedules
PIPELINE = drive_head(5, "view_chunks: 2\n") + semantic_stylize(
    20, "{method: average}", "{iterations: 2, temperature: 100, content_stats: matched, zero_sh_rest: true}") + """\
  - name: frames
    uses: render_frames
    partition: sequence_style
    inputs: {store: stylize.store, boxes: recon, manifest: ingest.manifest}
    params: {frames: all, camera: "00", fps: 10, sh_degree: 0}
  - name: augment_frames
    uses: augment_frames
    partition: sequence_style_chunk
    inputs: {store: stylize.store, boxes: recon, manifest: ingest.manifest}
    params: {cameras: ["00", "01"], sh_degree: 0}
  - {name: augment, uses: augment_dataset, partition: style, inputs: {frames: augment_frames.frames, manifest: ingest.manifest}}
publish:
  outputs/drive/{sequence}/{style}.mp4: frames.video.mp4
  outputs/drive_kitti360/{style}: augment.dataset
scheduler: {workers: 0, retries: 0}
"""

SEQUENCE_STAGES = {"ingest", "recon", "features", "autoencoder", "lift", "scene_cache"}


def _add_sequence(root: Path, name: str, seed: int, scratch: Path) -> None:
    """Generate the tiny drive with ``seed`` (another street, other cars) and
    file it under ``root`` as sequence ``name``. A KITTI-360 root has one
    calibration, so ``root``'s is kept (the seeds' cameras differ by under a
    degree of tilt; this test counts tasks, not PSNR)."""
    from fpgs_flow.samples.drive import SEQUENCE, generate_drive

    src = scratch / f"seed{seed}"
    generate_drive(src, "tiny", seed)
    for rel in ("data_2d_raw/{}", "data_poses/{}", "depths/{}", "data_2d_semantics/train/{}",
                "data_3d_semantics/train/{}", "data_3d_bboxes/train/{}.xml", "data_3d_bboxes/train_full/{}.xml"):
        a, b = src / rel.format(SEQUENCE), root / rel.format(name)
        shutil.copytree(a, b) if a.is_dir() else shutil.copy2(a, b)


def _batch(d: Path, seqs: list[str]) -> tuple[dict[str, dict], float]:
    """`fpgs-flow batch-stylize` over ``seqs`` x the styles folder; the run
    record's tasks and the wall time."""
    from typer.testing import CliRunner

    from fpgs_flow.cli.app import app

    (d / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: {d / 'kitti'}\nsequences: [{', '.join(seqs)}]\n"
                                  "test_every: 4\n")
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, ["batch-stylize", str(d / "pipeline.yaml")])
    dt = time.perf_counter() - t0
    assert r.exit_code == 0, r.output
    run_id = (d / "ws" / "runs" / "latest").read_text().strip()
    return json.loads((d / "ws" / "runs" / f"{run_id}.json").read_text())["tasks"], dt


def _executed(tasks: dict[str, dict]) -> dict[str, dict]:
    return {k: t for k, t in tasks.items() if t["status"] == "executed"}


def _per_stage(tasks: dict[str, dict]) -> dict[str, int]:
    return dict(sorted(Counter(t["stage"] for t in tasks.values()).items()))


@pytest.mark.skipif(not WEIGHTS.is_dir(), reason="needs ../shared/weights")
def test_a_new_style_or_sequence_runs_only_its_own_tasks(tmp_path, monkeypatch):
    monkeypatch.setenv("FPGS_FLOW_WEIGHTS", str(WEIGHTS))
    d, scratch = tmp_path / "batch", tmp_path / "scratch"
    from fpgs_flow.samples.drive import generate_drive

    generate_drive(d / "kitti", "tiny", 0)  # sequence 0000, its calibration and the 3 styles
    _add_sequence(d / "kitti", SEQS[1], 1, scratch)
    for s in STYLES:  # a reference image and its label map (the labels encoder's) per style
        for part in ("images", "semantics"):
            shutil.copytree(d / "kitti" / "styles" / s / part, d / "styles" / s / part)
    (d / "pipeline.yaml").write_text(PIPELINE)

    # 2 sequences x 3 styles, from nothing
    tasks, dt = _batch(d, SEQS[:2])
    first = _executed(tasks)
    print(f"\n2 sequences x 3 styles: {len(first)} tasks executed, {len(tasks) - len(first)} cached, in {dt:.0f} s: "
          f"{_per_stage(first)}")
    assert len(first) == len(tasks)
    per = _per_stage(first)
    assert all(per[s] == 2 for s in SEQUENCE_STAGES)
    assert per["dictionary"] == per["augment"] == 3
    assert per["stylize"] == per["frames"] == 6 and per["augment_frames"] == 12
    for seq in SEQS[:2]:
        for s in STYLES:
            assert (d / "outputs" / "drive" / seq / f"{s}.mp4").is_file()
            assert (d / "outputs" / "drive_kitti360" / s / "data_2d_raw" / seq / "image_01" / "data_rect"
                    / "0000000007.png").is_file()

    # a 4th style: a new reference folder (sunset's image darkened, its labels)
    shutil.copytree(d / "styles" / "sunset", d / "styles" / "dusk")
    for img in (d / "styles" / "dusk" / "images").glob("*.png"):
        cv2.imwrite(str(img), (cv2.imread(str(img)) * 0.5).astype(np.uint8))
    tasks, dt = _batch(d, SEQS[:2])
    fourth = _executed(tasks)
    print(f"4th style: {len(fourth)} tasks executed, {len(tasks) - len(fourth)} cached, in {dt:.0f} s: "
          f"{_per_stage(fourth)}")
    assert all(t["partition"].get("style") == "dusk" for t in fourth.values()), sorted(fourth)
    assert _per_stage(fourth) == {"augment": 1, "augment_frames": 4, "dictionary": 1, "frames": 2, "stylize": 2}
    assert all(tasks[k]["status"] == "cached" for k in tasks if k not in fourth)
    assert (d / "outputs" / "drive_kitti360" / "dusk" / "augmentation.json").is_file()

    # a 3rd sequence: only its own tasks, for every style. The per-style trees
    # join all sequences, so each is re-assembled (hard links, nothing rendered)
    _add_sequence(d / "kitti", SEQS[2], 2, scratch)
    tasks, dt = _batch(d, SEQS)
    third = _executed(tasks)
    print(f"3rd sequence: {len(third)} tasks executed, {len(tasks) - len(third)} cached, in {dt:.0f} s: "
          f"{_per_stage(third)}")
    own = {k: t for k, t in third.items() if t["stage"] != "augment"}
    assert all(t["partition"].get("sequence") == SEQS[2] for t in own.values()), sorted(own)
    assert _per_stage(third) == {**{s: 1 for s in SEQUENCE_STAGES}, "augment": 4, "augment_frames": 8,
                                 "frames": 4, "stylize": 4}
    assert all(tasks[k]["status"] == "cached" for k in tasks if k not in third)
    for s in (*STYLES, "dusk"):
        info = json.loads((d / "outputs" / "drive_kitti360" / s / "augmentation.json").read_text())
        assert sorted(info["sequences"]) == SEQS


def test_a_sequence_added_to_the_manifest_keeps_the_other_tasks_keys(tmp_path):
    """The keys themselves (a plan, nothing run): a task partitioned by
    sequence is keyed by, and handed, its own entry of ``sequences``; the
    style dictionary reads no manifest; a task over all sequences sees them all."""
    from fpgs_flow.engine.config import load_pipeline
    from fpgs_flow.engine.plan import Planner, task_dataset

    (tmp_path / "styles" / "a").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "styles" / "a" / "ref.png"), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "pipeline.yaml").write_text("""workspace: ws
dataset: drive.yaml
styles: styles
stages:
  - {name: ingest, uses: ingest, partition: sequence}
  - {name: everything, uses: ingest}
  - {name: dictionary, uses: style_dictionary, partition: style, params: {encoder: {name: labels}}}
""")

    def keys(seqs: list[str]) -> tuple[dict[str, str], dict]:
        (tmp_path / "drive.yaml").write_text(f"name: d\nreader: kitti360\nroot: kitti\nsequences: [{', '.join(seqs)}]\n")
        p = load_pipeline(tmp_path / "pipeline.yaml")
        planner = Planner(p, read_only=True)
        tasks = {t.id: (t, s) for s in p.stages for t in planner.expand(s)}
        seen = {i: task_dataset(p, s, t.partition) for i, (t, s) in tasks.items()}
        return {i: t.key for i, (t, _) in tasks.items()}, seen

    before, _ = keys(SEQS[:2])
    after, seen = keys(SEQS)
    changed = sorted(i for i in after if before.get(i) != after[i])
    assert changed == ["everything[_]", f"ingest[sequence={SEQS[2]}]"]
    assert seen[f"ingest[sequence={SEQS[0]}]"]["sequences"] == [SEQS[0]]
    assert seen["everything[_]"]["sequences"] == SEQS and seen["dictionary[style=a]"] is None
