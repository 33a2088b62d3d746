"""The city pipeline text the tests, benchmarks and the hostile round share
(fpgs_flow.samples.city_pipelines) is the YAML it says it is."""

from __future__ import annotations

import yaml

from fpgs_flow.samples import city_pipelines as city


def test_the_pieces_parse_to_the_stages_they_name():
    text = (city.pipeline_head("deeper/ws", extra=city.SUNSET) + city.block_stages("iterations: 3", prior="iterations: 5")
            + city.LABEL_FEATURES + city.chunked_lift("merge.store")
            + city.stage("render", "render", partition="chunk", inputs="store: lift.store"))
    doc = yaml.safe_load(text)
    assert doc["workspace"] == "deeper/ws" and doc["dataset"] == "city.yaml"
    assert doc["styles"] == {"sunset": "ds/styles/sunset/images/*.png"}
    stages = {s["name"]: s for s in doc["stages"]}
    assert list(stages) == ["ingest", "partition", "prior", "reconstruct", "merge", "features", "lift_views", "lift",
                            "render"]
    assert stages["partition"]["params"] == {"grid": [2, 1]}
    assert stages["reconstruct"] == {"name": "reconstruct", "uses": "reconstruct", "partition": "block",
                                     "inputs": {"manifest": "ingest.manifest", "blocks": "partition.blocks",
                                                "prior": "prior.store"},
                                     "params": {"iterations": 3}}
    assert stages["features"]["params"] == {"encoder": {"name": "labels"}}
    assert stages["lift"]["inputs"]["sums"] == "lift_views.sums" and stages["lift"]["inputs"]["gaussians"] == "merge.store"
    assert "prior" not in yaml.safe_load(city.pipeline_head() + city.block_stages("iterations: 3"))["stages"][2]["inputs"]


def test_the_manifest_names_the_city_root():
    assert yaml.safe_load(city.city_manifest("town", extra="scene: {ply: s.ply}\n")) == {
        "name": "city", "reader": "colmap", "root": "town", "sequences": ["0"], "test_every": 8, "scene": {"ply": "s.ply"}}
