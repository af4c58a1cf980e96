"""Sinusoidal 2-D position encoding: half of the dimensions for the row, half for the column.

For an axis index p and k = 0 .. dim/4 - 1: value 2k is sin(p * w_k) and 2k+1 is cos(p * w_k).
The frequencies w_k (`freq`):
  "exp"   (default; the authors' released code): w_k = exp(-2 * rate * k), i.e. exp(-0.01 j) for
          even column j of an axis's code;
  "power" (the text's formula, 1/100^(2i/d)): w_k = base^(-2k / d) with base 100 and d = dim/2,
          the width of one axis's code (128 of the 256 values).
The product's default computes the code directly on the cell index, so
off-grid positions (negative or past the edge) get their own codes. The original release
instead looks up a fixed table (29 rows) with index trunc(pixel offset / patch size) and
Python-style wrap-around for negative indices; both are options here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


FREQ_FORMS = ("exp", "power")


@dataclass(frozen=True)
class PositionConfig:
    dim: int = 256            # total: dim/2 for the row, dim/2 for the column
    rate: float = 0.01        # freq "exp": even column j of a half uses frequency exp(-rate * j)
    index: str = "cell"       # "cell": p = row (col); "pixel_over_patch": p = trunc(row*stride / patch)
    table_rows: int | None = None   # None: compute directly; N: look up an N-row table, negatives wrap
    stride: int = 52
    patch: int = 48
    freq: str = "exp"         # "exp": exp(-rate * j); "power": 1 / base^(2k / (dim/2)) (see the module docstring)
    base: float = 100.0       # freq "power" only

    def __post_init__(self):
        if self.freq not in FREQ_FORMS:
            raise ValueError(f"unknown position-encoding frequencies {self.freq!r}: choose {' or '.join(FREQ_FORMS)}")


def axis_index(p: torch.Tensor, cfg: PositionConfig) -> torch.Tensor:
    if cfg.index == "cell":
        idx = p.long()
    elif cfg.index == "pixel_over_patch":
        idx = torch.div(p.long() * cfg.stride, cfg.patch, rounding_mode="trunc")
    else:
        raise ValueError(f"unknown position index mode {cfg.index!r}")
    if cfg.table_rows is not None:
        if ((idx < -cfg.table_rows) | (idx >= cfg.table_rows)).any():
            raise ValueError(f"position index outside the {cfg.table_rows}-row table")
        idx = torch.remainder(idx, cfg.table_rows)   # -1 -> last row, as Python indexing does
    return idx


def frequencies(half: int, rate: float = 0.01, freq: str = "exp", base: float = 100.0) -> torch.Tensor:
    """[half / 2] float32: the angular frequency of each sin/cos pair of one axis's code."""
    j = torch.arange(0, half, 2, dtype=torch.float32)     # the even columns 0, 2, ..., i.e. 2k
    if freq == "exp":
        return torch.exp(j * -rate)
    if freq == "power":
        return torch.pow(torch.tensor(float(base)), -j / half)
    raise ValueError(f"unknown position-encoding frequencies {freq!r}: choose {' or '.join(FREQ_FORMS)}")


def encode_axis(idx: torch.Tensor, half: int, rate: float, freq_form: str = "exp", base: float = 100.0) -> torch.Tensor:
    freq = frequencies(half, rate, freq_form, base).to(idx.device)
    ang = idx.float()[:, None] * freq[None]
    out = torch.empty(len(idx), half, device=idx.device)
    out[:, 0::2] = torch.sin(ang)
    out[:, 1::2] = torch.cos(ang)
    return out


def encode(position: torch.Tensor, cfg: PositionConfig = PositionConfig()) -> torch.Tensor:
    """[B, 2] (row, col) -> [B, dim]."""
    half = cfg.dim // 2
    return torch.cat([encode_axis(axis_index(position[:, 0], cfg), half, cfg.rate, cfg.freq, cfg.base),
                      encode_axis(axis_index(position[:, 1], cfg), half, cfg.rate, cfg.freq, cfg.base)], 1)
