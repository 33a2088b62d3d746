"""What a stylisation is asked to do: :class:`StylizeOptions` (shared by the
stages, the CLI and the library) and the callables the transfer takes."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from torch import Tensor

from .kernel import Precision

#: (n, latent_dim) latents -> (n, D) decoded semantic features
LatentDecoder = Callable[[Tensor], Tensor]
#: (fraction done, message)
Progress = Callable[[float, str], None]


class StylizeOptions(BaseModel):
    """Options of the transfer itself (shared by the stage, CLI and library)."""

    model_config = ConfigDict(extra="forbid")
    iterations: int = Field(2, ge=1, le=1000, description="iterative transfer passes (paper: 2)")
    temperature: float = Field(100.0, gt=0, description="softmax temperature of the style attention")
    attention: Literal["dot", "cosine"] = "dot"
    eps: float = Field(0.01, ge=0, description="added to sigma_c in AdaIN (official: 0.01)")
    opacity_threshold: float = Field(0.0, ge=0, lt=1, description="statistics use Gaussians with opacity > this")
    zero_sh_rest: bool = False
    semantic: bool = True
    content_stats: Literal["global", "matched"] = Field(
        "global", description="content mean/std of AdaIN: global over the scene (official) or per matched dictionary row")
    precision: Precision = Field(
        "float32", description="float32, or bfloat16 hidden layers (faster on CPUs with AMX / AVX512-BF16; colours within ~2e-3)")
