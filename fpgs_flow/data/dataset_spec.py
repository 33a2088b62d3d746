"""Dataset manifests (``data_manifests/*.yaml``): which reader, where, what.

Example::

    name: sample_city
    reader: colmap                      # colmap | kitti360 | nerfstudio | a plugin's
    root: ../workspace/datasets/sample_city   # relative to this YAML file
    sequences: ["0"]
    frames: "0:63"                      # START:END, inclusive (optional)
    cameras: ["00", "01"]               # kitti360 cameras (optional)
    test_every: 8                       # every 8th frame is a test frame
    references:                         # style name -> images (globs, relative to root)
      sunset: styles/sunset/images/*.png
    synthetic: {kind: city, size: small, seed: 0}   # how to regenerate root
    # (a city may add surfels: N, which also writes scene.ply, a surfel
    # stand-in for a trained scene of N Gaussians, when it is missing)
    scene:                              # a scene trained elsewhere (optional; stage import_scene)
      ply: trained/point_cloud.ply      # relative to this YAML file
      format: nerfstudio                # inria (default) | gsplat | nerfstudio
      transforms: trained/dataparser_transforms.json   # nerfstudio's frame (optional)

:func:`load_dataset_spec` validates the file (errors name the file, the
field and its line) and returns a plain dict with ``root`` absolute and the
reference patterns absolute; a ``scene`` block's paths are made absolute
too (the block is left out when the file has none, so the keys of
manifests without one do not move).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from fpgs_flow.engine.write_paths import url_problem
from fpgs_flow.engine.yamlsource import YAMLSourceError, load_yaml_with_lines
from fpgs_flow.errors import UserInputError
from fpgs_flow.recorded_paths import logical_path

from .common import camera_names, checked_frame_range


class SyntheticSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["city", "drive"]
    size: Literal["tiny", "small", "medium", "large", "long", "long_tiny"] = "small"
    seed: int = Field(0, ge=0, le=2**32 - 1, strict=True)
    #: city only: also write the scene block's .ply, a surfel stand-in for a
    #: trained scene of about this many Gaussians (fpgs-flow synth surfels)
    surfels: int | None = Field(None, ge=1, le=10**9, strict=True)
    #: then fit those surfels to every training view for this many epochs
    #: (fpgs-flow synth surfels --fit-epochs)
    surfel_fit_epochs: int = Field(0, ge=0, le=1000, strict=True)
    #: every rate of that fit times this (fpgs-flow synth surfels --fit-lr-scale)
    surfel_fit_lr_scale: float = Field(1.0, ge=0.01, le=100.0)
    #: the last this many of those epochs at surfel_fit_anneal_lr_scale
    #: (fpgs-flow synth surfels --fit-anneal-epochs, --fit-anneal-lr-scale)
    surfel_fit_anneal_epochs: int = Field(0, ge=0, le=1000, strict=True)
    surfel_fit_anneal_lr_scale: float = Field(1.0, ge=0.01, le=100.0)

    @model_validator(mode="after")
    def _city_only(self) -> SyntheticSpec:
        if self.surfel_fit_epochs and self.surfels is None:
            raise ValueError("surfel_fit_epochs fits the surfels: give surfels too")
        if self.surfel_fit_lr_scale != 1.0 and not self.surfel_fit_epochs:
            raise ValueError("surfel_fit_lr_scale scales the surfel fit: give surfel_fit_epochs too")
        if self.surfel_fit_anneal_epochs > self.surfel_fit_epochs:
            raise ValueError(f"surfel_fit_anneal_epochs {self.surfel_fit_anneal_epochs} are the last of the "
                             f"surfel_fit_epochs: give at most {self.surfel_fit_epochs}")
        if self.surfel_fit_anneal_lr_scale != 1.0 and not self.surfel_fit_anneal_epochs:
            raise ValueError("surfel_fit_anneal_lr_scale scales the anneal epochs: give surfel_fit_anneal_epochs too")
        if self.kind == "drive" and (self.size == "large" or self.surfels is not None):
            raise ValueError("the synthetic drive has no size large and no surfels (city only)")
        if self.kind == "city" and self.size in ("long", "long_tiny"):
            raise ValueError(f"the synthetic city has no size {self.size} (the drive's curved route only)")
        return self


#: the manifest's surfel fit knobs and their defaults (each one of
#: :class:`fpgs_flow.samples.surfel_fit.SurfelFit`'s, prefixed ``surfel_fit_``)
SURFEL_FIT_DEFAULTS = {"surfel_fit_epochs": 0, "surfel_fit_lr_scale": 1.0, "surfel_fit_anneal_epochs": 0,
                       "surfel_fit_anneal_lr_scale": 1.0}


class SceneSpec(BaseModel):
    """A scene trained elsewhere, imported by the ``import_scene`` stage."""

    model_config = ConfigDict(extra="forbid")
    ply: str
    format: Literal["inria", "gsplat", "nerfstudio"] = "inria"
    #: nerfstudio's dataparser_transforms.json (its training frame)
    transforms: str | None = None


class DatasetSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    #: a registered reader (:mod:`fpgs_flow.data.readers`; a pipeline's
    #: plugins are imported before its dataset manifest is read)
    reader: str
    root: str
    sequences: list[str] = Field(default_factory=list)
    frames: str | None = None
    cameras: list[str] | None = None
    #: every n-th frame is a test frame (0: none)
    test_every: int = Field(8, ge=0, le=1_000_000, strict=True)
    references: dict[str, str | list[str]] = Field(default_factory=dict)
    synthetic: SyntheticSpec | None = None
    scene: SceneSpec | None = None
    description: str | None = None

    @model_validator(mode="after")
    def _surfels_need_a_scene(self) -> DatasetSpec:
        if self.synthetic is not None and self.synthetic.surfels is not None and self.scene is None:
            raise ValueError("synthetic.surfels writes the scene block's ply: add scene: {ply: ...}")
        return self

    @field_validator("reader")
    @classmethod
    def _reader(cls, v: str) -> str:
        from .readers import check_reader_name  # late: loads the reader modules and plugins

        return check_reader_name(v)

    @field_validator("frames")
    @classmethod
    def _frames(cls, v: str | None) -> str | None:
        return checked_frame_range(v)

    @field_validator("root")
    @classmethod
    def _root(cls, v: str) -> str:
        from fpgs_flow.engine.write_paths import OBJECT_STORE_SCHEMES

        if "://" in v and v.split("://", 1)[0].lower() in OBJECT_STORE_SCHEMES:
            return v  # a dataset on an object store: mirrored at load (load_dataset_spec)
        problem = url_problem(v)
        if problem:
            raise ValueError(problem)
        return v

    @field_validator("cameras", mode="before")
    @classmethod
    def _cameras(cls, v: Any) -> Any:
        return camera_names(v)


def mirrored_root(url: str) -> Path:
    """This machine's mirror of a dataset root on an object store (its
    credentials from the store's usual environment), brought up to date."""
    import os
    import tempfile

    from fpgs_flow.engine.mirror import mirror, mirror_folder
    from fpgs_flow.engine.objectstore import Location
    from fpgs_flow.engine.worker_cache import pin

    cache = Path(os.environ.get("FPGS_FLOW_CACHE") or Path(tempfile.gettempdir()) / f"fpgs-flow-cache-{os.getuid()}")
    dest = mirror_folder(url.rstrip("/"), cache / "datasets")
    dest.mkdir(parents=True, exist_ok=True)
    pin(dest)  # planned from for this whole process: a worker's eviction sharing the folder must leave it
    mirror(Location(url), dest)
    return dest


def load_dataset_spec(path: str | Path) -> dict[str, Any]:
    """Read and validate a dataset manifest YAML; reading writes nothing.

    While what a ``synthetic`` block makes (the root, a surfel scene) is
    missing, the ``references`` are left out (they cannot match yet) and
    ``pending`` says so: :mod:`fpgs_flow.samples.recipe` gives the pipeline
    that makes it.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: dataset manifest not found")

    try:  # the pipeline's loader: UTF-8, no duplicate keys, no alias bombs
        data, lines = load_yaml_with_lines(p)
    except YAMLSourceError as e:
        where = f"{p} line {e.line}" if e.line else str(p)
        raise UserInputError(f"{where}: {e.detail}") from None
    if not isinstance(data, dict):
        raise UserInputError(f"{p}: a dataset manifest must be a YAML mapping")
    try:
        spec = DatasetSpec.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        field = ".".join(str(x) for x in err["loc"]) or "(top level)"
        loc = tuple(err["loc"])
        line = next((lines[loc[:i]] for i in range(len(loc), 0, -1) if loc[:i] in lines), None)
        where = f"{p} line {line}" if line else str(p)
        raise UserInputError(f"{where}: field '{field}': {err['msg']}") from None
    out = spec.model_dump()
    if "://" in spec.root:  # on an object store: read from this machine's mirror, which workers mirror too
        if spec.synthetic is not None:
            raise UserInputError(f"{p}: field 'root': a synthetic dataset is made on a local disk, not at {spec.root}")
        root = mirrored_root(spec.root)
        out["root_url"] = spec.root
    else:
        root = logical_path(p.resolve().parent / spec.root)  # a published link keeps its name
    out["root"] = str(root)
    out["spec_path"] = str(p.resolve())
    if spec.synthetic is not None and spec.synthetic.surfels is None:
        del out["synthetic"]["surfels"]  # absent, so the keys of manifests without it do not move
    if spec.synthetic is not None:  # knobs at their defaults are absent, so older manifests' keys do not move
        for knob, default in SURFEL_FIT_DEFAULTS.items():
            if out["synthetic"][knob] == default:
                del out["synthetic"][knob]
    if spec.scene is None:
        del out["scene"]
    else:
        here = p.resolve().parent
        out["scene"]["ply"] = str(logical_path(here / spec.scene.ply))
        if spec.scene.transforms is not None:
            out["scene"]["transforms"] = str(logical_path(here / spec.scene.transforms))
    ply = Path(out["scene"]["ply"]) if spec.scene is not None else None
    missing, by_hand = [], []  # what the manifest's synthetic block has yet to make, and the commands that make it
    syn = spec.synthetic
    if syn is not None and not root.exists():
        missing.append(f"synthetic dataset {root}")
        by_hand.append(f"fpgs-flow synth {syn.kind} --size {syn.size} --seed {syn.seed} --out {root}")
    if syn is not None and syn.surfels is not None and ply is not None and not ply.exists():
        missing.append(f"surfel scene {ply}")
        fit = "".join(f" --{knob[len('surfel_'):].replace('_', '-')} {getattr(syn, knob):g}"
                      for knob, default in SURFEL_FIT_DEFAULTS.items() if getattr(syn, knob) != default)
        by_hand.append(f"fpgs-flow synth surfels --dataset {root} --gaussians {syn.surfels}{fit} --out {ply}")
    if missing:
        out["references"] = {}  # they cannot match yet
        out["pending"] = (f"{' and '.join(missing)} {'is' if len(missing) == 1 else 'are'} not generated yet:"
                          f" `fpgs-flow run` generates it (by hand: {'; '.join(by_hand)})")
        return out
    out["references"] = {name: [str(root / g) for g in ([pat] if isinstance(pat, str) else pat)] for name, pat in spec.references.items()}
    return out
