"""The contracts between the step pipeline (and the trainers) and the two MapDream modules.

The compact default (`MapModule`, `Policy`, `BEVTokenizer`) implements them; a
transformers-based Janus-Pro map module or a VLM policy implements the same methods and
plugs into `MapDreamModel` without changes to the pipeline, server or trainers. GRPO needs
exactly these two views of each module: sampled tokens with their log-probs, and
differentiable teacher-forced log-probs of given tokens.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from mapdream.model.context import StepContext
from mapdream.model.decoding import Generated, SamplingConfig


@runtime_checkable
class MapGenerator(Protocol):
    """p_phi(M_t | O_t, o_t, I): generates BEV tokens autoregressively."""

    n_tokens: int

    def generate(
        self, ctx: StepContext, sampling: SamplingConfig, generator: torch.Generator | None
    ) -> Generated:
        """BEV tokens (B, n_tokens) and their log-probs under the sampling distribution."""
        ...

    def logprobs(self, ctx: StepContext, tokens: torch.Tensor, temperature: float) -> torch.Tensor:
        """Teacher-forced log-probs (B, n_tokens) of `tokens`, differentiable."""
        ...


@runtime_checkable
class BEVCodec(Protocol):
    """Maps between BEV images (uint8 (B, S, S, 3)) and their discrete tokens."""

    def encode(self, bev: torch.Tensor) -> torch.Tensor:
        """uint8 BEV (B, S, S, 3) -> token ids (B, n_tokens)."""
        ...

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids (B, n_tokens) -> uint8 BEV (B, S, S, 3) in the GT code space."""
        ...

    def embed_codes(self, tokens: torch.Tensor) -> torch.Tensor:
        """Token ids (B, n_tokens) -> code vectors (B, n_tokens, code_dim) for the policy."""
        ...


@runtime_checkable
class NavPolicy(Protocol):
    """pi_theta(a_{t:t+N-1} | O_t, o_t, M_t, I): emits an action chunk as text tokens."""

    def generate(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        sampling: SamplingConfig,
        generator: torch.Generator | None,
    ) -> Generated:
        """Output tokens (B, N + 1) and their log-probs."""
        ...

    def logprobs(
        self,
        ctx: StepContext,
        map_codes: torch.Tensor | None,
        tokens: torch.Tensor,
        temperature: float,
    ) -> torch.Tensor:
        """Teacher-forced log-probs (B, N + 1) of `tokens`, differentiable."""
        ...
