"""Datasets: readers of COLMAP, KITTI-360 and nerfstudio data (and plugins'
formats, through the registry of :mod:`.readers`) into parquet manifests
(:mod:`.manifest`, :mod:`.ingest`), dataset manifests YAML
(:mod:`.dataset_spec`). The synthetic datasets written in those formats
are made above this package, in :mod:`fpgs_flow.samples`. Submodules import their heavy dependencies themselves, so
importing this package stays cheap."""
