"""Dataset readers: one registry, after nerfstudio's dataparsers.

A reader is a :class:`DatasetReader` subclass that declares, in one place:

- ``name``: what ``reader:`` in a dataset manifest, the ``ingest`` stage's
  ``reader`` param and ``fpgs-flow ingest NAME ROOT`` say;
- ``options``: a pydantic model (a :class:`ReaderOptions` subclass) of its
  knobs, validated before anything is read; the CLI makes one option of each
  field (``--field-name``, its description as help) and the stage fills the
  fields it shares with its own params (``test_every``, ``frames``,
  ``cameras``, ``undistort``) plus its ``options:`` mapping;
- ``detect(root)``: does this folder look like the reader's format (the
  ingest stage on a ``synth`` output, ``fpgs-flow init``);
- ``files(root, options)``: what an ingest reads, listed without decoding
  anything (the stage's cache key: editing one of them re-runs ingest);
- ``read(root, options, ctx)``: the :class:`~fpgs_flow.data.manifest.IngestResult`.

``@register_reader`` adds the class. The built-in readers live in
:mod:`.colmap`, :mod:`.kitti360` and :mod:`.nerfstudio`; a package adds its
own through the ``fpgs_flow.readers`` entry-point group (an entry names a
module; importing it registers its readers), and a pipeline through its
``plugins:`` list (the module is imported before the dataset manifest is
checked). docs/datasets.md ("Adding a dataset reader") walks through one.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fpgs_flow.errors import UserInputError
from fpgs_flow.imagefiles import IMAGE_SUFFIXES
from fpgs_flow.plugins import PluginGroup
from fpgs_flow.recorded_paths import logical_path

from .common import ImageChecker
from .manifest import IngestResult
from .undistort import check_undistort_mode

ENTRY_POINT_GROUP = "fpgs_flow.readers"
#: the built-in reader modules, in detection order: a nerfstudio capture
#: processed from COLMAP data also holds sparse/, so transforms.json wins
BUILTIN_MODULES = ("fpgs_flow.data.nerfstudio", "fpgs_flow.data.kitti360", "fpgs_flow.data.colmap")
#: the option the CLI and the ingest stage point at ``OUT/undistorted`` when
#: unset: where a reader writes the files it derives (undistorted images),
#: inside the manifest folder (the artifact) rather than beside the dataset
CACHE_OPTION = "cache_dir"
NAME = re.compile(r"[a-z][a-z0-9_]*")


def option(default: Any, help: str, *, flag: str | None = None, **constraints: Any) -> Any:
    """A reader option field: its default, the help the CLI shows, and the
    CLI flag when it is not ``--field-name`` (the bounds, ``ge=0``..., are
    checked by the model and shown by the CLI)."""
    return Field(default, description=help, json_schema_extra={"flag": flag} if flag else None, **constraints)


class ReaderOptions(BaseModel):
    """The options every reader takes; subclass it for a reader's own."""

    model_config = ConfigDict(extra="forbid")
    test_every: int = option(8, "Every N-th frame is a test frame; 0 = none.", ge=0, le=1_000_000)


class UndistortOptions(ReaderOptions):
    """The options of a reader whose cameras may be distorted (the pipeline's
    renderers are pinhole): see :mod:`fpgs_flow.data.undistort`."""

    undistort: str = option("opencv", "opencv: undistort distorted cameras to pinhole into --cache; carry: keep the "
                                      "coefficients (for a distortion-aware renderer).")
    cache_dir: Path | None = option(None, "Undistortion cache folder (default OUT/undistorted).", flag="--cache")

    @field_validator("undistort")
    @classmethod
    def _mode(cls, v: str) -> str:
        return check_undistort_mode(v)


@dataclass(frozen=True)
class ReadContext:
    """What ``read`` is handed beside its options: the image checker (decodes
    each image once to check it exists and has the size the poses say, and
    remembers files already checked) and the progress callback."""

    checker: ImageChecker
    progress: Callable[[float, str], None]


class DatasetReader(ABC):
    """One dataset format. Subclass it, set the class attributes, write
    ``detect`` and ``read`` (``files`` lists the whole root unless a reader
    knows better) and decorate the class with :func:`register_reader`."""

    #: the reader's name: lower case letters, digits and ``_``
    name: ClassVar[str]
    #: one line: the CLI command's help
    summary: ClassVar[str]
    #: what ``detect`` looks for, as messages name it ("transforms.json")
    layout: ClassVar[str]
    #: the CLI's help for ROOT
    root_help: ClassVar[str] = "Dataset root."
    options: ClassVar[type[ReaderOptions]] = ReaderOptions
    #: True: a dataset holds several sequences and the options have a
    #: ``sequence`` field; an ingest of several reads each and concatenates
    #: them (the CLI repeats ``--sequence``; the stage can partition by it)
    per_sequence: ClassVar[bool] = False
    #: commented lines ``fpgs-flow init`` adds to the data manifest it writes
    init_lines: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def detect(self, root: Path) -> bool:
        """Whether ``root`` looks like this reader's format (cheap: no decoding)."""

    @abstractmethod
    def read(self, root: Path, options: Any, ctx: ReadContext) -> IngestResult:
        """Read the dataset at ``root`` (an existing folder) into an IngestResult."""

    def files(self, root: Path, options: Any) -> list[Path]:
        """The files an ingest of ``root`` reads (sorted; missing folders give none)."""
        return tree(root)

    def sequences(self, root: Path) -> list[str]:
        """The sequences a per-sequence dataset holds (``init`` checks ``--sequence`` against them)."""
        return []

    def has_label_maps(self, root: Path, sequences: list[str]) -> bool:
        """Whether the dataset has per-frame label maps (``init`` then picks the labels encoder)."""
        return False


_REGISTRY: dict[str, DatasetReader] = {}
_builtins_loaded = False
_PLUGINS = PluginGroup(ENTRY_POINT_GROUP)

R = TypeVar("R", bound=type[DatasetReader])


def register_reader(cls: R) -> R:
    """Class decorator: register a reader under its ``name``. Importing the
    same class again (a reloaded module) replaces it; another class of the
    same name is an error."""
    for attr in ("name", "summary", "layout"):
        if not isinstance(getattr(cls, attr, None), str):
            raise TypeError(f"reader class {cls.__qualname__} needs a class attribute {attr!r} (a str)")
    if not NAME.fullmatch(cls.name):
        raise ValueError(f"reader name {cls.name!r}: lower case letters, digits and '_', starting with a letter")
    if not (isinstance(cls.options, type) and issubclass(cls.options, ReaderOptions)):
        raise TypeError(f"reader {cls.name!r}: options must be a ReaderOptions subclass")
    if cls.per_sequence and "sequence" not in cls.options.model_fields:
        raise TypeError(f"reader {cls.name!r} is per_sequence: its options need a 'sequence' field")
    old = _REGISTRY.get(cls.name)
    if old is not None and (type(old).__module__, type(old).__qualname__) != (cls.__module__, cls.__qualname__):
        raise ValueError(f"reader {cls.name!r} is registered twice ({type(old).__module__} and {cls.__module__})")
    _REGISTRY[cls.name] = cls()
    return cls


def load_readers() -> Mapping[str, DatasetReader]:
    """The registry: the built-in readers and those of the entry-point group
    (imported once per process; a pipeline's plugins register themselves
    when the pipeline is loaded). A plugin that fails to import is left out
    and named when a reader that is missing is asked for: one broken
    package does not take the other readers (or the CLI) down with it."""
    global _builtins_loaded
    if not _builtins_loaded:
        _builtins_loaded = True  # first: a plugin that looks a reader up while importing sees the builtins
        for name in BUILTIN_MODULES:
            importlib.import_module(name)
    _PLUGINS.load()
    return _REGISTRY


def reader_names() -> list[str]:
    return sorted(load_readers())


def get_reader(name: str) -> DatasetReader:
    readers = load_readers()
    try:
        return readers[name]
    except KeyError:
        raise UserInputError(f"unknown reader {name!r}; choose one of {', '.join(sorted(readers))} (a plugin "
                             f"registers more: docs/datasets.md, 'Adding a dataset reader'){_PLUGINS.failures()}") from None


def check_reader_name(name: str) -> str:
    """``name`` when it is registered; ValueError otherwise (for validators)."""
    get_reader(name)
    return name


def reader_options(reader: DatasetReader, values: Mapping[str, Any]) -> Any:
    """``values`` validated by the reader's options model; a bad one is one
    line naming the reader and the option."""
    try:
        return reader.options.model_validate(dict(values))
    except ValidationError as e:
        err = e.errors()[0]
        field = ".".join(str(x) for x in err["loc"]) or "(options)"
        if err["type"] == "extra_forbidden":
            raise UserInputError(f"reader {reader.name} has no option {field!r} (it takes "
                                 f"{', '.join(reader.options.model_fields)})") from None
        msg = str(err["ctx"]["error"]) if err["type"] == "value_error" and "error" in err.get("ctx", {}) else err["msg"]
        raise UserInputError(f"reader {reader.name}, option {field!r}: {msg}") from None


def dataset_root(root: str | Path) -> Path:
    """The opening every reader shares: the root as given (a root published
    as a link keeps its name), which must be a folder."""
    r = logical_path(root)
    if not r.is_dir():
        raise FileNotFoundError(f"{r}: dataset root not found")
    return r


def read_with(reader: DatasetReader, root: str | Path, options: Mapping[str, Any], *, checker: ImageChecker | None = None,
              progress: Callable[[float, str], None] | None = None) -> IngestResult:
    """Validate the options, check the root, and read it."""
    opts = reader_options(reader, options)
    ctx = ReadContext(checker or ImageChecker(), progress or (lambda f, m: None))
    return reader.read(dataset_root(root), opts, ctx)


def detect_reader(root: str | Path) -> str:
    """The first registered reader (built-ins first, in detection order)
    whose ``detect`` accepts ``root``."""
    r = Path(root)
    readers = list(load_readers().values())
    # built-ins first, whenever a plugin registered itself: a plugin cannot take over their datasets
    readers.sort(key=lambda x: BUILTIN_MODULES.index(type(x).__module__) if type(x).__module__ in BUILTIN_MODULES
                 else len(BUILTIN_MODULES))
    for reader in readers:
        if reader.detect(r):
            return reader.name
    looked = [reader.layout for reader in readers]
    listed = ", ".join(looked[:-1]) + f" or {looked[-1]}" if len(looked) > 1 else looked[0]
    raise UserInputError(f"{r}: cannot tell the dataset format (no {listed})")


def tree(folder: Path) -> list[Path]:
    """Every file under ``folder``, sorted (none when it is missing)."""
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []


def has_images(folder: Path) -> bool:
    """Whether ``folder`` holds an image file anywhere below it."""
    return folder.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in folder.rglob("*"))
