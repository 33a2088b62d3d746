"""Stage types: each module is named after the stage type it registers
(``merge.py`` registers ``merge``), except that a stage and the collector of
its partitions share one (``evaluate_views``/``collect_evaluation``,
``evaluate_semantics``/``collect_semantics``, ``style_scene_cache`` beside
``stylize``). Beside them: ``_kinds`` (the artifact kinds), ``_weights`` and
``_dimensions`` (the plan-time partition dimensions ``sequence`` and
``style`` and the dataset manifest reader). The package is registered in the ``fpgs_flow.stages``
entry-point group (pyproject.toml), so the engine imports every module here
to register its stages: keep module-level imports light (import torch, cv2
and zarr inside the stage function)."""

from . import _kinds  # noqa: F401  (the artifact kinds the stages declare; light)
