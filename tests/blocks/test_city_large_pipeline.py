"""pipeline_city_large.yaml end to end, shrunk: the same stage graph (ingest ->
import_scene -> partition -> index_scene -> features -> autoencoder -> lift_views
in view chunks -> lift per block -> merge -> scene_cache -> dictionary -> stylize x 3 -> render and
baseline2d in view chunks -> collect_views -> evaluate in view chunks -> report) on the tiny town, whose surfel scene the
dataset manifest generates on first run, as data_manifests/city_large.yaml
does for the large town."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from fpgs_flow.data.dataset_spec import load_dataset_spec
from fpgs_flow.errors import UserInputError

REPO = Path(__file__).resolve().parents[2]
# every training view's discs, 2 px finest (test_synth_surfels' count knob): fewer views' coarse
# discs (6,000) render the tiny town's training views barely better than their mean colour, the
# margin import_scene's registration check asks of any scene
SURFELS = 12_000
FIT_EPOCHS, ANNEAL_EPOCHS = 2, 1  # the manifest's fit, shortened: one epoch at its rate, one annealed
#: lower iterations and counts only; names, stage types, inputs and partitions stay the file's
SHRINK = {
    "partition": {"grid": [2, 2]},
    "autoencoder": {"epochs": 1, "min_steps": 30, "pixels_per_frame": 1024, "max_pixels_per_step": 1024},
    "dictionary": {"clusters": 4},
    "stylize": {"iterations": 1},
}


def shrunk_project(folder: Path) -> Path:
    """pipeline_city_large.yaml and its dataset manifest, pointed at a tiny town (generated on first run)."""
    pipe = yaml.safe_load((REPO / "pipeline_city_large.yaml").read_text())
    data = yaml.safe_load((REPO / pipe["dataset"]).read_text())
    data.update(name="city_tiny", root="town")
    data["synthetic"].update(size="tiny", surfels=SURFELS, surfel_fit_epochs=FIT_EPOCHS,
                             surfel_fit_anneal_epochs=ANNEAL_EPOCHS)
    data["scene"]["ply"] = "town_surfels.ply"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "city.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    pipe.update(workspace="ws", dataset="data/city.yaml", view_chunks=2)
    pipe["scheduler"].update(workers=0)  # in this process: the test suite shares the cores
    for s in pipe["stages"]:
        s.setdefault("params", {}).update(SHRINK.get(s["name"], {}))
    (folder / "pipeline.yaml").write_text(yaml.safe_dump(pipe, sort_keys=False))
    return folder / "pipeline.yaml"


def test_city_large_manifest_declares_the_large_town_and_its_surfel_scene():
    spec = load_dataset_spec(REPO / "data_manifests" / "city_large.yaml")
    assert spec["synthetic"] == {"kind": "city", "size": "large", "seed": 0, "surfels": 3_000_000,
                                 "surfel_fit_epochs": 20, "surfel_fit_lr_scale": 4.0, "surfel_fit_anneal_epochs": 2}
    assert spec["scene"]["ply"].endswith("city_large_surfels.ply") and spec["scene"]["format"] == "inria"
    if spec.get("pending"):  # not generated here: plan and status say how
        assert "fpgs-flow synth" in spec["pending"]


def test_surfels_key_is_city_only_needs_a_scene_and_leaves_other_keys_alone(tmp_path):
    base = "name: c\nreader: colmap\nroot: town\n"
    (tmp_path / "a.yaml").write_text(base + "synthetic: {kind: city, size: tiny, seed: 0}\n")
    assert load_dataset_spec(tmp_path / "a.yaml")["synthetic"] == {"kind": "city", "size": "tiny", "seed": 0}
    (tmp_path / "b.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100}\n")
    with pytest.raises(UserInputError, match="b.yaml: .*synthetic.surfels writes the scene block's ply"):
        load_dataset_spec(tmp_path / "b.yaml")
    # the town is there, its surfel scene not yet: plan says how to make it
    (tmp_path / "town").mkdir()
    (tmp_path / "d.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100}\nscene: {ply: s.ply}\n")
    pending = load_dataset_spec(tmp_path / "d.yaml")["pending"]
    assert f"fpgs-flow synth surfels --dataset {tmp_path / 'town'} --gaussians 100 --out {tmp_path / 's.ply'}" in pending
    (tmp_path / "f.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100, surfel_fit_epochs: 4}\n"
                                     "scene: {ply: s.ply}\n")
    assert "--gaussians 100 --fit-epochs 4 --out" in load_dataset_spec(tmp_path / "f.yaml")["pending"]
    (tmp_path / "g.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100, surfel_fit_epochs: 4, "
                                     "surfel_fit_lr_scale: 2}\nscene: {ply: s.ply}\n")
    g = load_dataset_spec(tmp_path / "g.yaml")
    assert g["synthetic"]["surfel_fit_lr_scale"] == 2.0 and "--fit-epochs 4 --fit-lr-scale 2 --out" in g["pending"]
    (tmp_path / "i.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100, surfel_fit_epochs: 4, "
                                     "surfel_fit_anneal_epochs: 1, surfel_fit_anneal_lr_scale: 0.5}\nscene: {ply: s.ply}\n")
    i = load_dataset_spec(tmp_path / "i.yaml")
    assert i["synthetic"]["surfel_fit_anneal_epochs"] == 1 and "surfel_fit_lr_scale" not in i["synthetic"]
    assert "--fit-epochs 4 --fit-anneal-epochs 1 --fit-anneal-lr-scale 0.5 --out" in i["pending"]
    # the pipeline that `run` runs first: the town is a folder made by hand, so only its surfels
    from fpgs_flow.samples.recipe import dataset_recipe

    path, recipe = dataset_recipe(i)
    assert path == tmp_path / ".fpgs-flow-samples" / "town" / "pipeline.yaml" and recipe["dataset"] == "../../town"
    assert recipe["stages"] == [{"name": "surfels", "uses": "synth_surfels", "params": {
        "gaussians": 100, "fit": {"epochs": 4, "anneal_epochs": 1, "anneal_lr_scale": 0.5}}}]
    assert recipe["publish"] == {"../../s.ply": "surfels.scene.ply"}
    (tmp_path / "town").rmdir()  # no town either: synth makes it, and the surfels take it as their input
    _, recipe = dataset_recipe(load_dataset_spec(tmp_path / "i.yaml"))
    assert [(s["uses"], s.get("inputs")) for s in recipe["stages"]] == [("synth", None), ("synth_surfels", {"dataset": "synth.dataset"})]
    assert recipe["publish"] == {"../../town": "synth.dataset", "../../s.ply": "surfels.scene.ply"}
    for knobs, error in [("surfel_fit_epochs: 2, surfel_fit_anneal_epochs: 3", "anneal_epochs 3 are the last of the "
                                                                              "surfel_fit_epochs: give at most 2"),
                         ("surfel_fit_epochs: 2, surfel_fit_anneal_lr_scale: 0.5", "give surfel_fit_anneal_epochs too")]:
        (tmp_path / "j.yaml").write_text(base + f"synthetic: {{kind: city, size: tiny, surfels: 100, {knobs}}}\n"
                                         "scene: {ply: s.ply}\n")
        with pytest.raises(UserInputError, match=f"j.yaml.*{error}"):
            load_dataset_spec(tmp_path / "j.yaml")
    (tmp_path / "h.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfels: 100, surfel_fit_lr_scale: 2}\n"
                                     "scene: {ply: s.ply}\n")
    with pytest.raises(UserInputError, match="h.yaml.*surfel_fit_lr_scale scales the surfel fit: give surfel_fit_epochs"):
        load_dataset_spec(tmp_path / "h.yaml")
    (tmp_path / "e.yaml").write_text(base + "synthetic: {kind: city, size: tiny, surfel_fit_epochs: 4}\n")
    with pytest.raises(UserInputError, match="e.yaml.*surfel_fit_epochs fits the surfels: give surfels too"):
        load_dataset_spec(tmp_path / "e.yaml")
    (tmp_path / "c.yaml").write_text(base + "synthetic: {kind: drive, size: large}\nscene: {ply: s.ply}\n")
    with pytest.raises(UserInputError, match="c.yaml line 4: .*city only"):
        load_dataset_spec(tmp_path / "c.yaml")


@pytest.fixture(scope="module")
def city_run(tmp_path_factory):
    from fpgs_flow.engine.execute import run_pipeline
    from fpgs_flow.engine.prepare import load_prepared
    from fpgs_flow.style.weights import find_weights_folder

    weights = find_weights_folder()
    if weights is None:
        pytest.skip("published weights folder absent (stylize needs the style networks)")
    folder = tmp_path_factory.mktemp("city_large")
    pipeline = shrunk_project(folder)
    assert "fpgs-flow synth city" in load_dataset_spec(folder / "data" / "city.yaml")["pending"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FPGS_FLOW_WEIGHTS", str(weights))
        res = run_pipeline(load_prepared(pipeline))  # makes the town and its surfels first, as `run` does
        again = run_pipeline(load_prepared(pipeline))
    return folder, res, again


def meta(res, task: str) -> dict:
    return json.loads((res.artifacts[task] / "_meta.json").read_text())


def test_shrunk_city_large_pipeline_runs_to_the_report(city_run):
    from fpgs_flow.gaussians.store import GaussianStore

    folder, res, again = city_run
    assert res.ok, res.errors
    # the manifest generated the town and its surfel scene; import_scene took it and checked it
    assert (folder / "data" / "town_surfels.ply").is_file()
    imp = meta(res, "import_scene[_]")["record"]
    assert abs(imp["n_gaussians"] - SURFELS) <= 0.1 * SURFELS
    assert imp["registration_pooled_psnr"] >= imp["registration_flat_psnr"] + 0.5
    # the training views were lifted in view chunks (each view once), lift
    # reduced each block's rows from them, and the merge put every row back
    parts = [json.loads((res.artifacts[t] / "report.json").read_text()) for t in sorted(res.artifacts)
             if t.startswith("lift_views[chunk=")]
    assert len(parts) == 2 and all(p["views_used"] > 0 for p in parts)
    blocks = sorted(t for t in res.artifacts if t.startswith("lift[block="))
    assert len(blocks) == 4
    reps = [json.loads((res.artifacts[t] / "report.json").read_text()) for t in blocks]
    assert all(r["from_view_sums"] and r["views_used"] == sum(p["views_used"] for p in parts) for r in reps)
    merged = GaussianStore.open(res.artifacts["lift_merge[_]"] / "store")
    assert merged.n == imp["n_gaussians"] and merged.row_bounds is not None
    assert merged.read(["latents"], 0, 10)["latents"].shape == (10, 16)
    # renders read through the spatial index, within 3x of what they draw, in
    # view chunks that collect_views joins
    chunks = [meta(res, t)["record"] for t in sorted(res.artifacts) if t.startswith("render_original_chunks[chunk=")]
    assert len(chunks) == 2 and all(0 < r["bytes_read_per_view"] <= 3 * r["bytes_drawn_per_view"] for r in chunks)
    assert meta(res, "render_original[_]")["record"]["views"] == sum(r["views"] for r in chunks)
    styles = sorted(t for t in res.artifacts if t.startswith("stylize[style="))
    assert styles == ["stylize[style=night]", "stylize[style=sunset]", "stylize[style=winter]"]
    assert all(f"evaluate[style={s}]" in res.artifacts for s in ("night", "sunset", "winter"))
    # the semantic accuracy is computed once, not per style, in view chunks
    # added up, and the report shows it
    sem = meta(res, "evaluate_semantics[_]")["record"]
    assert 0 < sem["pixel_accuracy"] <= 1
    sem_parts = [meta(res, t)["record"] for t in sorted(res.artifacts) if t.startswith("evaluate_semantics_chunks[chunk=")]
    assert len(sem_parts) == 2 and all(r["views"] > 0 for r in sem_parts)
    assert sem["views"] == sum(r["views"] for r in sem_parts) == sum(r["test_views"] for r in chunks)
    # every style is evaluated in view chunks too, summed up per style
    ev_parts = [meta(res, t)["record"] for t in sorted(res.artifacts) if t.startswith("evaluate_chunks[")]
    assert len(ev_parts) == 2 * 3 and all(r["pairs"] > 0 and r["test_views"] > 0 for r in ev_parts)
    night = json.loads((res.artifacts["evaluate[style=night]"] / "metrics.json").read_text())["styles"]["night"]
    assert night["test_views"]["views"] == sem["views"] and night["style_fidelity"]["fpgs"]["swd_lab"] > 0
    assert sum(r["pairs"] for r in ev_parts) == 3 * sum(c["pairs"] for c in night["consistency"].values())
    shown = json.loads((folder / "report_city_large" / "metrics.json").read_text())["semantic_accuracy"]
    assert shown["pixel_accuracy"] == pytest.approx(sem["pixel_accuracy"], abs=1e-4)
    index = folder / "report_city_large" / "index.html"
    assert index.is_file() and "sunset" in index.read_text()
    # an unchanged second run executes nothing
    assert again.ok and not again.ids("executed") and len(again.ids("cached")) == len(res.statuses)
