"""Temporal encodings of graph tokens by their normalized original frame time t in [0, 1].

All share ``forward(tokens [B, m, d], t [B, m]) -> [B, m, d]``. Times are scaled by ``time_scale``
(positions 0..time_scale, ``model.time_scale``) so that the encodings separate frames that are close
in time.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dygenc.errors import ParamsError


def _frequencies(dim: int, base: float = 10000.0) -> Tensor:
    return base ** (-torch.arange(0, dim, 2, dtype=torch.float32) / dim)  # [dim / 2]


class RotaryTimeEncoding(nn.Module):
    """RoPE (Su et al.): rotates each pair of channels by an angle proportional to time, so that the
    dot product of two encoded tokens depends on their time difference only."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.register_buffer("inv_freq", _frequencies(dim), persistent=False)

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        angles = (t * self.time_scale).unsqueeze(-1) * self.inv_freq  # [B, m, d/2]
        cos, sin = angles.cos().to(tokens.dtype), angles.sin().to(tokens.dtype)
        even, odd = tokens[..., 0::2], tokens[..., 1::2]
        rotated = torch.stack([even * cos - odd * sin, even * sin + odd * cos], dim=-1)
        return rotated.flatten(-2)


class SinusoidalTimeEncoding(nn.Module):
    """APE (Vaswani et al.): adds fixed sinusoids of the (scaled) time."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.register_buffer("inv_freq", _frequencies(dim), persistent=False)

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        angles = (t * self.time_scale).unsqueeze(-1) * self.inv_freq
        pe = torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)
        return tokens + pe.to(tokens.dtype)


class LearnableTimeEncoding(nn.Module):
    """TE (Cong et al., GraphMixer): cos(w * t + b) with learnable frequencies and phases, added to
    the tokens. Created once, registered, trained and saved with the model."""

    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()
        self.time_scale = time_scale
        self.linear = nn.Linear(1, dim)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # GraphMixer's initialization: frequencies spread over many orders of magnitude, no phase
        with torch.no_grad():
            dim = self.linear.out_features
            self.linear.weight.copy_((1.0 / 10 ** torch.linspace(0, 9, dim)).unsqueeze(1))
            self.linear.bias.zero_()

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        return tokens + torch.cos(self.linear((t * self.time_scale).unsqueeze(-1))).to(tokens.dtype)


class NoTimeEncoding(nn.Module):
    def __init__(self, dim: int, time_scale: float) -> None:
        super().__init__()

    def forward(self, tokens: Tensor, t: Tensor) -> Tensor:
        return tokens


TEMPORAL_ENCODINGS: dict[str, type[nn.Module]] = {
    "none": NoTimeEncoding,
    "rope": RotaryTimeEncoding,
    "ape": SinusoidalTimeEncoding,
    "te": LearnableTimeEncoding,
}


def build_temporal_encoding(kind: str, dim: int, time_scale: float) -> nn.Module:
    if kind not in TEMPORAL_ENCODINGS:
        raise ParamsError(
            f"model.temporal_encoding={kind!r} is not valid; choose one of: {', '.join(TEMPORAL_ENCODINGS)}"
        )
    return TEMPORAL_ENCODINGS[kind](dim, time_scale)
