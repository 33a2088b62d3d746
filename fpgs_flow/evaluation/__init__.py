"""Evaluation of stylised scenes: image metrics, multi-view warp error, the 2D
per-frame baseline and the static HTML report.

Science code only: nothing here knows about dask or the engine (the stages in
``stages/render.py``, ``stages/baseline2d.py``, ``stages/evaluate.py`` and ``stages/report.py``
adapt it; the report gets the timings and provenance it shows as plain data)."""
