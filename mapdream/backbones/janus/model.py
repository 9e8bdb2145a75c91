"""The paper's model behind the step: a Janus-Pro map module and an NVILA-style policy.

It offers the pipeline what `MapDreamModel` offers (`mapdream.model.interfaces.StepModel`):
the instruction and each new frame encoded once (a frame's cache entry holds its 36 VQ ids
for the map module and its projected SigLIP features for the policy), a context per step
(`JanusContext`: up to 9 frames uniform over the episode, first and latest kept, as the
authors pick them), a map module with sampled and teacher-forced log-probs, a BEV codec
(Janus's VQ model) and a policy whose text answers are parsed by the authors' rules into
up to 9 primitive actions. A checkpoint holds `map_module.safetensors` (transformers' Janus
keys), `policy.safetensors` (`vision_tower.*`, `mm_projector.*`, `llm.*`), both tokenizers,
`config.json` (with `"backbone": "janus"`) and the manifest; it is verified on load as every
checkpoint is (hashes, limits, shapes on the meta device before any weight is allocated).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from mapdream.backbones.janus.config import JanusMapConfig
from mapdream.backbones.janus.modeling import (
    JanusBEVCodec,
    JanusContext,
    JanusMapModule,
    centre_crops,
)
from mapdream.backbones.janus.prompt import (
    TOKENIZER_FILE,
    build_tokenizer,
    encode_instruction,
    load_tokenizer,
)
from mapdream.model.checkpoint import (
    CONFIG,
    CheckpointError,
    CheckpointLimits,
    check_shapes,
    header_shapes,
    load_component,
    read_manifest,
    write_checkpoint,
)
from mapdream.model.context import history_slots
from mapdream.model.decoding import Generated, SamplingConfig
from mapdream.model.interfaces import EncodedChunk

BACKBONE = "janus"
COMPONENTS = ("map_module", "policy")


@dataclass(frozen=True)
class _Frame:
    frame_size_px: int


@dataclass(frozen=True)
class _Bev:
    n_tokens: int
    bev_size_px: int
    codebook_size: int


@dataclass(frozen=True)
class JanusBackboneConfig:
    """The two modules' configs plus what every caller of the step reads of a config."""

    map_module: JanusMapConfig = field(default_factory=JanusMapConfig.tiny)
    policy: Any = field(default_factory=lambda: _nvila_config("tiny"))  # an NvilaConfig
    size: str = "tiny"  # the preset it was built from (informative)
    # the step's switches, fixed for this backbone (the compact model's names)
    use_map: bool = True
    use_poses: bool = False
    map_samples: int = 1
    map_temperature: float = 1.0
    map_guidance: float = 0.0
    stop_gate: bool = False
    stop_gate_threshold: float = 0.0
    stop_gate_force: float | None = None

    @property
    def chunk_actions(self) -> int:
        """At most 9 primitive actions per answer (3 segments of 3 steps), or the policy's cap."""
        from mapdream.backbones.nvila.text_actions import MAX_CHUNK_ACTIONS

        cap = getattr(self.policy, "max_actions", None)
        return MAX_CHUNK_ACTIONS if cap is None else min(cap, MAX_CHUNK_ACTIONS)

    @property
    def frame(self) -> _Frame:
        """Frames may come in any size; the warm-up sends the map module's crop size."""
        return _Frame(self.map_module.frame_px)

    @property
    def bev(self) -> _Bev:
        m = self.map_module
        return _Bev(m.n_tokens, m.frame_px, m.codebook_size)

    @property
    def history_frames(self) -> int:
        return self.map_module.max_frames - 1

    def to_json(self) -> str:
        data = {
            "backbone": BACKBONE,
            "size": self.size,
            "map_module": self.map_module.to_dict(),
            "policy": self.policy.to_dict(),
        }
        return json.dumps(data, indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JanusBackboneConfig:
        """From `to_json`'s object; a missing or unknown key is a ValueError naming it."""
        from mapdream.backbones.nvila.config import NvilaConfig

        expected = {"backbone", "size", "map_module", "policy"}
        if not isinstance(data, dict) or set(data) != expected:
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"a janus config has the keys {sorted(expected)}, got {got}")
        if not isinstance(data["policy"], dict):
            raise ValueError("the janus config's policy must be an object")
        return cls(
            JanusMapConfig.from_dict(data["map_module"]),
            NvilaConfig.from_dict(data["policy"]),
            str(data["size"]),
        )

    @classmethod
    def by_size(cls, size: str) -> JanusBackboneConfig:
        """`tiny` or `paper` (Janus-Pro-1B-like map module, NVILA-Lite-2B-like policy)."""
        return cls(JanusMapConfig.by_size(size), _nvila_config(size), size)


def _nvila_config(size: str):
    """The policy's preset of that size (imported here: its module needs transformers)."""
    from mapdream.backbones.nvila.config import NvilaConfig

    return NvilaConfig.tiny() if size == "tiny" else NvilaConfig.paper()


class JanusFrame(NamedTuple):
    """One frame's cache entry in a session: what both modules read of it."""

    vq_ids: torch.Tensor  # (36,) long
    features: torch.Tensor  # (T_img, d_llm) the policy's projected image tokens


class TextActionVocab:
    """The policy's answers -> primitive actions (the authors' rules, `text_actions`)."""

    def __init__(self, policy) -> None:
        self._policy = policy

    def parse(self, tokens: list[int]) -> ParsedChunk:
        ((actions, valid),) = self._policy.actions(torch.tensor([tokens], dtype=torch.long))
        return ParsedChunk(tuple(actions), bool(valid))


class ParsedChunk(NamedTuple):
    actions: tuple[int, ...]
    valid: bool


class NvilaStepPolicy(nn.Module):
    """The NVILA policy behind the step's `NavPolicy` contract: it reads the context's
    frames and instructions, and the decoded BEV image as its map input."""

    def __init__(self, net) -> None:
        super().__init__()
        self.net = net

    def generate(
        self,
        ctx: JanusContext,
        map_input: torch.Tensor | None,
        sampling: SamplingConfig,
        generator: torch.Generator | None,
        logit_bias: torch.Tensor | None = None,
    ) -> Generated:
        """Answer tokens (B, T) and log-probs; `map_input`: uint8 BEV (B, S, S, 3)."""
        if logit_bias is not None:
            raise ValueError("the janus backbone's policy has no STOP gate (no logit bias)")
        return self.net.generate(
            ctx.policy_frames, map_input, ctx.instructions, sampling, generator
        )

    def logprobs(
        self, ctx: JanusContext, map_input: torch.Tensor, tokens: torch.Tensor, temperature: float
    ) -> torch.Tensor:
        """Teacher-forced log-probs (B, T) of answer tokens, differentiable."""
        return self.net.logprobs(
            ctx.policy_frames, map_input, ctx.instructions, tokens, temperature
        )


class JanusBackboneModel(nn.Module):
    """Janus map module + NVILA policy, with the step-facing surface of `MapDreamModel`."""

    def __init__(
        self,
        config: JanusBackboneConfig,
        map_tokenizer,
        policy_tokenizer,
        version: str = "untrained",
    ) -> None:
        super().__init__()
        from mapdream.backbones.nvila.modeling import NvilaPolicy

        self.config = config
        self.version = version
        self.map_tokenizer = map_tokenizer
        self.policy_tokenizer = policy_tokenizer
        self.map_module = JanusMapModule(config.map_module, map_tokenizer)
        self.policy = NvilaStepPolicy(NvilaPolicy(config.policy, policy_tokenizer))
        self.bev_tokenizer = JanusBEVCodec(self.map_module)
        self.stop_gate = None
        self.actions = TextActionVocab(self.policy.net)

    # -- the step's surface (mapdream.model.interfaces.StepModel) --------------------------
    def encode_instruction(self, text: str) -> tuple[torch.Tensor, torch.Tensor]:
        """The instruction's map-tokenizer ids (L,) and mask (L,) (the policy reads words)."""
        ids = encode_instruction(
            self.map_tokenizer, text, self.config.map_module.instruction_max_tokens
        )
        return ids, torch.ones_like(ids, dtype=torch.bool)

    def encode_frames(self, frames: list[np.ndarray]) -> tuple[list[JanusFrame], list[JanusFrame]]:
        """Each new frame once through the VQ encoder and the policy's vision tower; the
        same entry serves as a current frame and, later, as a history frame."""
        px = self.config.map_module.frame_px
        ids = self.map_module.tokenize(torch.from_numpy(centre_crops(frames, px)))
        size = self.config.policy.image_size
        feats = self.policy.net.encode_frames(torch.from_numpy(centre_crops(frames, size)))
        entries = [JanusFrame(i, f) for i, f in zip(ids, feats, strict=True)]
        return entries, entries

    def build_context(self, sessions, currents, histories, poses=None) -> JanusContext:
        """Per session: up to `max_frames` of its frames (previous ones, then the current),
        uniform over the episode with the first and the current kept. Poses are unused."""
        n_max = self.config.map_module.max_frames
        rows = []
        for past, current in zip(histories, currents, strict=True):
            frames = [*past, current]
            rows.append([frames[j] for j in history_slots(len(frames), n_max)])
        width = max(len(r) for r in rows)
        ids = torch.zeros(len(rows), width, self.map_module.n_tokens, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.stack([f.vq_ids.cpu() for f in r])
        return JanusContext(
            ids,
            torch.tensor([len(r) for r in rows]),
            [s.instr_ids for s in sessions],
            [s.instruction for s in sessions],
            [torch.stack([f.features for f in r]) for r in rows],
        )

    def set_stop_gate_threshold(self, threshold: float, force: float | None = None) -> None:
        """As `MapDreamModel`'s: this backbone has no stop gate, so always a ValueError."""
        raise ValueError("this checkpoint has no stop gate (the janus backbone has none)")

    # -- what RFT needs beyond the step (mapdream.model.interfaces.RFTModel) ----------------
    def encode_actions(self, actions: Sequence[int]) -> EncodedChunk:
        """The longest prefix of `actions` (at most `chunk_actions`, cut after a STOP) that
        one answer in the authors' text format holds (3 segments of up to 3 steps) within
        the policy's `max_new_tokens`, and that answer's tokens, `<|im_end|>` included."""
        from mapdream.backbones.nvila.text_actions import STOP, format_text_actions

        ids = [int(a) for a in actions[: self.config.chunk_actions]]
        if STOP in ids:  # "stop" ends an answer: the expert's STOP padding is no action
            ids = ids[: ids.index(STOP) + 1]
        cap = self.config.policy.max_new_tokens
        for n in range(len(ids), 0, -1):
            try:
                tokens = self.policy_tokenizer.encode_answer(format_text_actions(ids[:n]))
            except ValueError:  # more than 3 segments (or not habitat ids)
                continue
            if len(tokens) <= cap:  # longer, the policy could never sample it
                return EncodedChunk(tuple(ids[:n]), tokens)
        raise ValueError(f"no answer of at most {cap} tokens holds the actions {ids[:1]}")

    def answer_length(self, tokens: Sequence[int]) -> int:
        """Up to the first stop token (`<|im_end|>`, `<|endoftext|>`), which counts; a row
        cut at `max_new_tokens` counts whole."""
        stops = set(self.policy_tokenizer.stop_ids)
        return next((i + 1 for i, t in enumerate(tokens) if int(t) in stops), len(tokens))

    def rft_modules(self) -> dict[str, list[nn.Module]]:
        """What reads the context and writes tokens: Janus's language model with its
        generation embedding, aligner and head; the policy's language model. Frozen: the VQ
        model (the BEV codec and the frames' ids), the understanding tower Janus never
        reads here, and the policy's SigLIP tower and projector, whose frame features the
        session caches at the rollout and the update replays (trained, they would get a
        gradient through the BEV image only)."""
        janus = self.map_module.janus.model
        map_parts = ("language_model", "generation_embeddings", "generation_aligner")
        return {
            "map_module": [getattr(janus, n) for n in (*map_parts, "generation_head")],
            "policy": [self.policy.net.llm],
        }

    # -- checkpoints ------------------------------------------------------------------------
    def components(self) -> dict[str, nn.Module]:
        """The parts saved one file each, under their libraries' own state-dict keys."""
        return {"map_module": self.map_module.janus, "policy": self.policy.net}

    def n_parameters(self) -> dict[str, int]:
        """Parameter count per component."""
        return {n: sum(p.numel() for p in m.parameters()) for n, m in self.components().items()}

    def _write_tokenizers(self, directory: Path) -> None:
        self.map_tokenizer.save(str(Path(directory) / TOKENIZER_FILE))
        self.policy_tokenizer.save(directory)

    def save(
        self, directory: str | os.PathLike, version: str | None = None, command: str | None = None
    ) -> Path:
        """Write a verified checkpoint directory (atomically)."""
        if version is not None:
            self.version = version
        return write_checkpoint(
            directory,
            self.config.to_json(),
            self.components(),
            self._write_tokenizers,
            self.version,
            command,
        )

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        map_location: str = "cpu",
        limits: CheckpointLimits | None = None,
    ) -> JanusBackboneModel:
        """Verify (hashes, limits, config, shapes on the meta device) and then load."""
        from mapdream.backbones.nvila.tokenizer import NvilaTokenizer

        d, limits = Path(directory), limits or CheckpointLimits()
        manifest = read_manifest(d)
        limits.check_files(d, manifest)
        try:
            config = JanusBackboneConfig.from_dict(json.loads((d / CONFIG).read_text()))
        except (ValueError, TypeError) as err:
            raise CheckpointError(
                f"checkpoint {d}: {CONFIG} is not a valid janus config: {err}"
            ) from None
        try:
            map_tok, policy_tok = load_tokenizer(d), NvilaTokenizer.load(d)
        except Exception as err:  # the tokenizers library raises its own exception types
            raise CheckpointError(f"checkpoint {d}: a tokenizer does not load: {err}") from None
        found = {name: header_shapes(d, name) for name in COMPONENTS}
        try:
            with torch.device("meta"):
                meta = cls(config, map_tok, policy_tok)
        except (ValueError, RuntimeError, TypeError) as err:
            raise CheckpointError(f"checkpoint {d}: {CONFIG} builds no model: {err}") from None
        limits.check_parameters(d, sum(p.numel() for p in meta.parameters()))
        for name, module in meta.components().items():
            expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
            check_shapes(d, name, expected, found[name])
        del meta
        model = cls(config, map_tok, policy_tok, manifest.model_version)
        for name, module in model.components().items():
            load_component(d, name, module)
        return model.to(map_location).eval()


def build_janus_model(size: str, seed: int = 0) -> JanusBackboneModel:
    """Random weights of the `tiny` or `paper` shapes, tokenizers built locally (no hub)."""
    from mapdream.backbones.nvila.prompt import prompt_corpus
    from mapdream.backbones.nvila.tokenizer import action_corpus, train_tokenizer

    config = JanusBackboneConfig.by_size(size)
    map_tok = build_tokenizer(min(config.map_module.vocab_size, 4096))
    # the prompt and the answers only: the default corpus renders simulator scenes
    policy_tok = train_tokenizer(
        min(config.policy.tokenizer_vocab_size, config.policy.vocab_size),
        prompt_corpus() + action_corpus(),
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return JanusBackboneModel(config, map_tok, policy_tok).eval()
