"""What a stylisation is asked to do: :class:`StylizeOptions` (shared by the
stages, the CLI and the library) and the callables the transfer takes."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

from ..params import bool_field, float_field, int_field

if TYPE_CHECKING:  # the CLI builds its options from this module: no torch at start-up
    from torch import Tensor  # noqa: F401  (named in the aliases below)

#: (n, latent_dim) latents -> (n, D) decoded semantic features
LatentDecoder = Callable[["Tensor"], "Tensor"]
#: (fraction done, message)
Progress = Callable[[float, str], None]
#: the transfer kernel's hidden-layer precision (fpgs_flow.style.kernel)
Precision = Literal["float32", "bfloat16"]


class StylizeOptions(BaseModel):
    """Options of the transfer itself, one definition for the stages, the CLI
    and the library (strict: pass Python numbers, as pipeline.yaml does)."""

    model_config = ConfigDict(extra="forbid")
    iterations: int = int_field(2, ge=1, le=1000, description="iterative transfer passes (paper: 2)")
    temperature: float = float_field(100.0, gt=0, le=1e6, description="softmax temperature of the style attention")
    attention: Literal["dot", "cosine"] = Field("dot", description="similarity of the style attention")
    eps: float = float_field(0.01, ge=0, description="added to sigma_c in AdaIN (official: 0.01)")
    opacity_threshold: float = float_field(0.0, ge=0, lt=1, description="statistics use Gaussians with opacity > this")
    zero_sh_rest: bool = bool_field(False, description="set the SH bands above DC of the stylised Gaussians to zero")
    semantic: bool = bool_field(True, description="semantic style matching (false: global AdaIN, the ablation)")
    content_stats: Literal["global", "matched"] = Field(
        "global", description="content mean/std of AdaIN: global over the scene (official) or per matched dictionary row")
    precision: Precision = Field(
        "float32", description="float32, or bfloat16 hidden layers (faster on CPUs with AMX / AVX512-BF16; colours within ~2e-3)")
