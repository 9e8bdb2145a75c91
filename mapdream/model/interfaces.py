"""The contracts between the step pipeline (and the trainers) and the two MapDream modules.

The compact default (`MapModule`, `Policy`, `BEVTokenizer`) implements them, and so do the
transformers-based Janus-Pro map module and NVILA-style policy (`mapdream.backbones`); each
model (`StepModel`) builds the context its own modules read (`StepContext` for the compact
one, `JanusContext` for the Janus one), so the pipeline, server and trainers stay the same.
GRPO needs exactly these two views of each module: sampled tokens with their log-probs, and
differentiable teacher-forced log-probs of given tokens.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple, Protocol, runtime_checkable

import torch
from torch import nn

from mapdream.model.context import StepContext
from mapdream.model.decoding import Generated, SamplingConfig

# the context a model's own modules read, built by its `StepModel.build_context`:
# `StepContext` for the compact model, `mapdream.backbones.janus.modeling.JanusContext`
Context = StepContext | object


@runtime_checkable
class MapGenerator(Protocol):
    """p_phi(M_t | O_t, o_t, I): generates BEV tokens autoregressively."""

    n_tokens: int

    def generate(
        self, ctx: Context, sampling: SamplingConfig, generator: torch.Generator | None
    ) -> Generated:
        """BEV tokens (B, n_tokens) and their log-probs under the sampling distribution."""
        ...

    def logprobs(self, ctx: Context, tokens: torch.Tensor, temperature: float) -> torch.Tensor:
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
        """Token ids (B, n_tokens) -> what the policy reads of the map: code vectors
        (B, n_tokens, code_dim) for the compact policy, the decoded uint8 image for a VLM."""
        ...


@runtime_checkable
class NavPolicy(Protocol):
    """pi_theta(a_{t:t+N-1} | O_t, o_t, M_t, I): emits an action chunk as text tokens."""

    def generate(
        self,
        ctx: Context,
        map_codes: torch.Tensor | None,
        sampling: SamplingConfig,
        generator: torch.Generator | None,
    ) -> Generated:
        """Output tokens (B, N + 1) and their log-probs."""
        ...

    def logprobs(
        self,
        ctx: Context,
        map_codes: torch.Tensor | None,
        tokens: torch.Tensor,
        temperature: float,
    ) -> torch.Tensor:
        """Teacher-forced log-probs (B, N + 1) of `tokens`, differentiable."""
        ...


@runtime_checkable
class StepModel(Protocol):
    """What `mapdream.pipeline.step` needs of a model, whichever its backbone.

    The compact `MapDreamModel` and the Janus-Pro + NVILA `JanusBackboneModel` implement it.
    A frame's cache entry and the context are the model's own types: the step only keeps
    the entries in the session, in order, and passes the context back to the model's
    modules (so nothing outside the model reads compact embeddings or our BPE ids).
    `config` offers the step's switches (`use_map`, `map_samples`, `map_temperature`,
    `chunk_actions`, `frame.frame_size_px`, `bev.n_tokens`, `stop_gate_threshold`, ...).
    """

    config: object
    version: str
    map_module: MapGenerator
    bev_tokenizer: BEVCodec
    policy: NavPolicy

    def encode_instruction(self, text: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The instruction's ids (L,) in the model's tokenizer and their mask (L,)."""
        ...

    def encode_frames(self, frames: list) -> tuple[Sequence, Sequence]:
        """uint8 RGB frames (H, W, 3), any sizes -> per frame its entry as the current
        frame and its entry as a history frame (cached in the session, computed once)."""
        ...

    def build_context(
        self, sessions: Sequence, currents: Sequence, histories: Sequence, poses: tuple | None
    ) -> object:
        """The batch's context from each session's instruction (`instr_ids`, `instr_mask`,
        `instruction`), its current entry, its previous entries and (optionally) poses."""
        ...


class EncodedChunk(NamedTuple):
    """A chunk of actions written as one well-formed answer of a model's policy."""

    actions: tuple[int, ...]  # habitat ids: what the answer holds (it parses back to these)
    tokens: list[int]  # the answer's tokens, its end token included


@runtime_checkable
class RFTModel(StepModel, Protocol):
    """What RFT (`mapdream-trainer rft`) needs of a model beyond the step, whichever its
    backbone: the expert's chunk as an answer of its own policy, how much of an output is
    the answer, the modules GRPO trains, and its own checkpoint writer."""

    def encode_actions(self, actions: Sequence[int]) -> EncodedChunk:
        """The longest prefix of `actions` (habitat ids: the expert's next `chunk_actions`,
        STOP-padded after a STOP) that one well-formed answer holds, and that answer's
        tokens, which `actions.parse` reads back to it with `valid=True`.

        Raises:
            ValueError: not even the first action fits in an answer.
        """
        ...

    def answer_length(self, tokens: Sequence[int]) -> int:
        """How many of one decision's output tokens are its answer, its end token included
        (the rest is padding, log-prob 0): the tokens GRPO's ratio and statistics count."""
        ...

    def rft_modules(self) -> dict[str, list[nn.Module]]:
        """The modules RFT trains, under "map_module" and "policy"; what encodes frames (its
        output is cached in the session and replayed) and the BEV codec stay frozen."""
        ...

    def save(self, directory, version: str | None = None, command: str | None = None) -> object:
        """Write a verified checkpoint directory (atomically); `registry.load_model` reads it."""
        ...
