"""The per-chunk arithmetic of the streamed transfer, rearranged for speed.

:func:`fpgs_flow.style.dense.stylize_dense` evaluates the paper's equations
with the plain modules (the reference); :class:`TransferKernel` computes the
same thing on a chunk of rows with fewer passes over memory, and the tests
compare the two. On CPUs the chunk's elementwise work costs as much as its
matmuls, so the kernel:

* composes MLP VGGNet's first two layers (a 1x1 colour transform followed by
  a linear layer, no nonlinearity between them) into one;
* evaluates each float32 layer with oneDNN's linear primitive with the ReLU
  (or the output's sigmoid) fused into it (:func:`linear_act`). On its 30-
  to 256-column layers MKL's sgemm, which ``F.linear`` calls, reached
  40-75 GFLOP/s on one thread of an AMD EPYC, oneDNN 95-180 (it picks the
  widest vector unit of any x86 CPU, MKL only of Intel's), and the layer's
  bias and activation cost no extra pass over memory; without oneDNN the
  kernel uses ``F.linear`` and in-place activations;
* folds AdaIN with global content statistics into the style table: since the
  attention rows sum to 1,
  ``A sigma * (f - mu_c) / (sigma_c + eps) + A mu = f * (A sigma') + A (mu - sigma' mu_c)``
  with ``sigma' = sigma / (sigma_c + eps)``, one matmul and one ``addcmul``;
* with ``content_stats: matched`` fetches the four per-row tables (style
  mean/std, content mean/std) with one matmul.

``precision="bfloat16"`` runs the hidden layers (64 -> 64, 64 -> 128 and the
decoder's 128 -> 128) and the table lookups in bfloat16 (``F.linear``), with
float32 input layer, softmax, output layer and statistics. The official code
evaluates these MLPs in half precision too (tiny-cuda-nn). On CPUs with AMX or
AVX512-BF16 its matmuls are about 3x faster and a whole style 10-30 % faster;
elsewhere it is slower. Colours then differ from float32 by about 2e-3 on
average (below one 8-bit step).
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor

from fpgs_flow.errors import UserInputError
from fpgs_flow.gaussians.layout import SH_C0

from .networks import StyleNets
from .options import Precision


def bf16_matmul_supported() -> bool:
    """Whether this CPU has native bfloat16 matmuls (oneDNN with AVX512-BF16 or AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.cache
def onednn_linear_available() -> bool:
    """Whether torch has oneDNN's fused linear + activation op and it runs here."""
    try:
        op = torch.ops.mkldnn._linear_pointwise
        x, w = torch.ones(2, 3), torch.ones(4, 3)
        return bool(torch.backends.mkldnn.is_available()) and torch.equal(op(x, w, None, "relu", [], ""), x @ w.T)
    except (AttributeError, RuntimeError):
        return False


_ACT = {"none": lambda t: t, "relu": torch.Tensor.relu_, "sigmoid": torch.Tensor.sigmoid_}


def linear_act(x: Tensor, w: Tensor, b: Tensor | None, act: str = "none") -> Tensor:
    """``act(x @ w.T + b)`` (act: none, relu or sigmoid): one oneDNN primitive
    for float32 where available, else ``F.linear`` and an in-place activation."""
    if x.dtype == torch.float32 and w.dtype == torch.float32 and onednn_linear_available():
        return torch.ops.mkldnn._linear_pointwise(x, w, b, act, [], "")
    return _ACT[act](F.linear(x, w, b))


class TransferKernel:
    """MLP VGGNet features and the AdaIN + decoder step for chunks of rows.

    Set the statistics of a pass with :meth:`set_global` or :meth:`set_matched`,
    then call :meth:`transfer` per chunk."""

    def __init__(self, nets: StyleNets, precision: Precision = "float32") -> None:
        if precision not in ("float32", "bfloat16"):
            raise UserInputError(f"unknown precision {precision!r} (float32 or bfloat16)")
        self.dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
        m = nets.mlp_vgg.model
        w0, b0, w1, b1 = (t.detach().float() for t in (m[0].weight, m[0].bias, m[1].weight, m[1].bias))
        self.w_in, self.b_in = w1 @ w0, w1 @ b0 + b1  # Linear(3,3) then Linear(3,64)
        self.w_mid, self.b_mid = self._cast(m[3].weight), self._cast(m[3].bias)
        self.w_feat, self.b_feat = self._cast(m[5].weight), self._cast(m[5].bias)
        dec = nets.decoder
        self.w_hid = self._cast(dec.hidden.weight)
        self.b_hid = None if dec.hidden.bias is None else self._cast(dec.hidden.bias)
        self.w_out = dec.out.weight.detach().float()
        self.b_out = None if dec.out.bias is None else dec.out.bias.detach().float()
        self.channels = int(self.w_feat.shape[0])
        self._table: Tensor | None = None
        self._table_t: Tensor | None = None
        self._matched = False
        self._eps = 0.0

    def _cast(self, t: Tensor | None) -> Tensor | None:
        return None if t is None else t.detach().to(self.dtype)

    # ------------------------------------------------------------------ features
    def features(self, rgb: Tensor) -> Tensor:
        """relu2_1 features (n, C) of colours (n, 3) in [0, 1], in the kernel's dtype."""
        h = linear_act(rgb.float(), self.w_in, self.b_in, "relu").to(self.dtype)
        h = linear_act(h, self.w_mid, self.b_mid, "relu")
        return linear_act(h, self.w_feat, self.b_feat, "relu")

    # ---------------------------------------------------------------- statistics
    def set_global(self, style_mean: Tensor, style_std: Tensor, mu_c: Tensor, sd_c: Tensor, eps: float) -> None:
        """Global content statistics (C,); the style code is per dictionary row
        (T, C), or one row (1, C) / (C,) without semantics."""
        scale = style_std.float().reshape(-1, self.channels) / (sd_c.float() + eps)
        shift = style_mean.float().reshape(-1, self.channels) - scale * mu_c.float()
        self._set_table(torch.cat([scale, shift], dim=1), matched=False)

    def set_matched(self, style_mean: Tensor, style_std: Tensor, row_mean: Tensor, row_std: Tensor, eps: float) -> None:
        """Content statistics per dictionary row (T, C) (``content_stats: matched``)."""
        self._set_table(torch.cat([t.float() for t in (style_mean, style_std, row_mean, row_std)], dim=1), matched=True)
        self._eps = eps

    def _set_table(self, table: Tensor, matched: bool) -> None:
        # cast once per pass, not per chunk; the lookup's weight is the (columns, T) transpose
        self._table = table.detach().to(self.dtype)
        self._table_t = self._table.t().contiguous()
        self._matched = matched

    def transfer(self, f: Tensor, attn: Tensor | None) -> Tensor:
        """New SH DC (n, 3) of features ``f`` (from :meth:`features`) under
        attention ``attn`` (n, T), or the single style code when ``None``."""
        if self._table is None:
            raise RuntimeError("set the pass's statistics first (set_global or set_matched)")
        c = self.channels
        if attn is None:
            if self._matched:
                raise ValueError("matched content statistics need the attention")
            code = self._table[0]
            x = torch.addcmul(code[c:], f, code[:c])
        else:
            codes = linear_act(attn.to(self.dtype), self._table_t, None)
            if self._matched:
                mean_w, std_w, mean_c, std_c = codes.split(c, dim=1)
                x = torch.addcmul(mean_w, f - mean_c, std_w / (std_c + self._eps))
            else:
                x = torch.addcmul(codes[:, c:], f, codes[:, :c])
        h = linear_act(x, self.w_hid, self.b_hid, "relu")
        return linear_act(h.float(), self.w_out, self.b_out, "sigmoid").sub_(0.5).div_(SH_C0)
