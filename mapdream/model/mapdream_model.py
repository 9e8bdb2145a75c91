"""The whole MapDream model: frame encoder, BEV tokenizer, map module, policy, tokenizer.

Components are separate modules saved as separate safetensors files, so stages can train or
freeze them one at a time (SPT trains tokenizer, then map module, then policy; RFT may freeze
either module) and a checkpoint can be checked file by file.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mapdream.model.bev_tokenizer import BEVTokenizer
from mapdream.model.checkpoint import (
    CONFIG,
    CheckpointError,
    CheckpointLimits,
    Manifest,
    check_shapes,
    header_shapes,
    load_component,
    read_manifest,
    write_checkpoint,
)
from mapdream.model.config import ModelConfig
from mapdream.model.context import StepContext, pack_history, pack_poses
from mapdream.model.frame_encoder import FrameEncoder, resize_frames
from mapdream.model.interfaces import EncodedChunk
from mapdream.model.map_module import MapModule, check_dreams
from mapdream.model.policy import ActionVocab, Policy
from mapdream.model.poses import Pose
from mapdream.model.stop_gate import StopGate
from mapdream.model.text_tokenizer import TextTokenizer

COMPONENTS = ("frame_encoder", "bev_tokenizer", "map_module", "policy")
GATE = "stop_gate"  # a component of the models whose config has one


class MapDreamModel(nn.Module):
    """All trainable parts plus the instruction tokenizer and action vocabulary."""

    def __init__(
        self, config: ModelConfig, tokenizer: TextTokenizer, version: str = "untrained"
    ) -> None:
        super().__init__()
        if tokenizer.vocab_size != config.text_vocab_size:
            raise ValueError(
                f"tokenizer has {tokenizer.vocab_size} ids but config.text_vocab_size is "
                f"{config.text_vocab_size}; build the config from the tokenizer"
            )
        self.config = config
        self.tokenizer = tokenizer
        self.version = version
        d = config.map_module.d_model
        self.frame_encoder = FrameEncoder(config.frame, d)
        self.bev_tokenizer = BEVTokenizer(config.bev, config.bev_channels)
        self.map_module = MapModule(config)
        self.policy = Policy(config, d_frame=d, d_code=config.bev.code_dim)
        self.stop_gate = StopGate(config, d_frame=d) if config.stop_gate else None
        self.actions = ActionVocab(
            tokenizer.action_token_ids, tokenizer.end_id, config.chunk_actions
        )

    def set_map_guidance(self, weight: float) -> None:
        """Decode maps with classifier-free guidance of this weight from now on (the config
        says so too, so that a saved checkpoint keeps it); 0: plain decoding."""
        if weight < 0:
            raise ValueError(f"map guidance must be >= 0, got {weight}")
        self.config = dataclasses.replace(self.config, map_guidance=float(weight))
        self.map_module.guidance = float(weight)

    def set_map_dreams(self, samples: int, temperature: float | None = None) -> None:
        """Act on `samples` maps sampled at `temperature` (None: the config's) from now on,
        each action token from the mean of the policy's distributions (the config says so
        too); 1: one greedy map."""
        temperature = self.config.map_temperature if temperature is None else float(temperature)
        check_dreams(samples, temperature, self.config.map_guidance)
        self.config = dataclasses.replace(
            self.config, map_samples=int(samples), map_temperature=temperature
        )

    def add_stop_gate(self, gate: StopGate, threshold: float | None = None) -> None:
        """Gate this model's STOP with `gate` from now on (the config says so too)."""
        threshold = self.config.stop_gate_threshold if threshold is None else float(threshold)
        self.config = dataclasses.replace(
            self.config,
            stop_gate=True,
            stop_gate_threshold=threshold,
            stop_gate_room_types=gate.room_types,
            stop_gate_near=gate.near_head is not None,
        )
        self.stop_gate = gate

    def remove_stop_gate(self) -> None:
        """Step ungated from now on (the config says so too); no-op without a gate."""
        self.config = dataclasses.replace(
            self.config,
            stop_gate=False,
            stop_gate_force=None,
            stop_gate_room_types=0,
            stop_gate_near=False,
        )
        self.stop_gate = None

    def set_stop_gate_threshold(self, threshold: float, force: float | None = None) -> None:
        """Veto STOP below this reach probability from now on (0: never), and stop the episode
        at `force` or above (None: never); needs a gate."""
        if self.stop_gate is None:
            raise ValueError(
                "this checkpoint has no stop gate (`mapdream-trainer stop-gate` adds one)"
            )
        force = None if force is None else float(force)
        self.config = dataclasses.replace(
            self.config, stop_gate_threshold=float(threshold), stop_gate_force=force
        )

    # -- the step's surface (mapdream.model.interfaces.StepModel) --------------------------
    def encode_instruction(self, text: str) -> tuple[torch.Tensor, torch.Tensor]:
        """Our BPE's ids (L,) and mask (L,), padded to `instruction_max_tokens`."""
        ids, mask = self.tokenizer.encode_batch([text], self.config.instruction_max_tokens)
        return ids[0], mask[0]

    def encode_frames(self, frames: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 RGB frames (H, W, 3) of any sizes -> current-frame tokens (F, Gc^2, C) and
        history tokens (F, Gh^2, C), on the model's device."""
        size = self.config.frame.frame_size_px
        # frame by frame: the frames of one request may differ in size (a robot's camera modes)
        flat = np.concatenate([resize_frames(f, size) for f in frames])
        device = next(self.parameters()).device  # inputs follow the model (CPU or GPU)
        return self.frame_encoder(torch.from_numpy(flat).to(device))

    def build_context(
        self,
        sessions: Sequence,
        currents: Sequence[torch.Tensor],
        histories: Sequence[Sequence[torch.Tensor]],
        poses: tuple[list[list[Pose]], list[Pose]] | None = None,
    ) -> StepContext:
        """O_t's slots (`pack_history`), o_t's tokens, the instructions' ids and, for a model
        that reads them, the history frames' poses (`pack_poses`)."""
        cfg, device = self.config, currents[0].device
        per_frame = cfg.frame.history_grid**2
        history, history_mask = pack_history(
            histories, cfg.history_frames, per_frame, cfg.map_module.d_model, device
        )
        history_pose = None
        if cfg.use_poses:
            history_pose = pack_poses(*poses, cfg.history_frames, per_frame, device)
        return StepContext(
            torch.stack([s.instr_ids for s in sessions]).to(device),
            torch.stack([s.instr_mask for s in sessions]).to(device),
            history,
            history_mask,
            torch.stack(list(currents)),
            history_pose,
        )

    # -- what RFT needs beyond the step (mapdream.model.interfaces.RFTModel) ----------------
    def encode_actions(self, actions: Sequence[int]) -> EncodedChunk:
        """The first `chunk_actions` actions (the expert's chunk is STOP-padded) as N action
        tokens and the end token; a ValueError for fewer."""
        chunk = tuple(int(a) for a in actions[: self.config.chunk_actions])
        return EncodedChunk(chunk, self.actions.encode(chunk))

    def answer_length(self, tokens: Sequence[int]) -> int:
        """Every output token counts: the policy always emits N actions and the end token."""
        return len(tokens)

    def rft_modules(self) -> dict[str, list[nn.Module]]:
        """RFT trains the map module and the policy; the frame encoder, the BEV tokenizer
        and a stop gate stay frozen."""
        return {"map_module": [self.map_module], "policy": [self.policy]}

    def components(self) -> dict[str, nn.Module]:
        """The trainable parts by name (the checkpoint's file names)."""
        names = COMPONENTS + ((GATE,) if self.stop_gate is not None else ())
        return {name: getattr(self, name) for name in names}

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
            self.tokenizer.save,
            self.version,
            command,
        )

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        map_location: str = "cpu",
        limits: CheckpointLimits | None = None,
    ) -> MapDreamModel:
        """Load a checkpoint after verifying every file's hash, and its config against the
        files' headers and `limits` before any weight is allocated; raises CheckpointError."""
        d = Path(directory)
        limits = limits or CheckpointLimits()
        manifest: Manifest = read_manifest(d)
        limits.check_files(d, manifest)
        try:
            config = ModelConfig.from_dict(json.loads((d / CONFIG).read_text()))
        except (ValueError, TypeError) as err:
            raise CheckpointError(
                f"checkpoint {d}: {CONFIG} is not a valid MapDream config: {err}"
            ) from None
        try:
            tokenizer = TextTokenizer.load(d)
        except Exception as err:  # the tokenizers library raises its own exception types
            raise CheckpointError(f"checkpoint {d}: the tokenizer does not load: {err}") from None
        cls._check_against_files(d, config, tokenizer, limits)
        model = cls(config, tokenizer, manifest.model_version)
        for name, module in model.components().items():
            load_component(d, name, module)
        return model.to(map_location).eval()

    @classmethod
    def _check_against_files(
        cls, d: Path, config: ModelConfig, tokenizer: TextTokenizer, limits: CheckpointLimits
    ) -> None:
        """Build the model a config describes on the meta device (shapes, no memory) and hold
        it against the limits and the tensors the files declare: a config that lies about a
        size (d_model 10^6) is refused in milliseconds, not after building it for real."""
        names = COMPONENTS + ((GATE,) if config.stop_gate else ())
        found = {name: header_shapes(d, name) for name in names}
        n_tensors = sum(len(shapes) for shapes in found.values())
        if config.repeated_blocks() > n_tensors:  # each block holds a tensor at least
            raise CheckpointError(
                f"checkpoint {d}: config.json asks for {config.repeated_blocks()} layers and "
                f"stages, more than the {n_tensors} tensors its files hold"
            )
        try:
            with torch.device("meta"):
                meta = cls(config, tokenizer)
        except (ValueError, RuntimeError, AssertionError) as err:
            raise CheckpointError(f"checkpoint {d}: {CONFIG} builds no model: {err}") from None
        limits.check_parameters(d, sum(p.numel() for p in meta.parameters()))
        for name, module in meta.components().items():
            expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
            check_shapes(d, name, expected, found[name])

    def n_parameters(self) -> dict[str, int]:
        """Parameter count per component."""
        return {
            name: sum(p.numel() for p in m.parameters()) for name, m in self.components().items()
        }


def build_model(config: ModelConfig, tokenizer: TextTokenizer, seed: int = 0) -> MapDreamModel:
    """A freshly initialized model whose text vocabulary matches the tokenizer."""
    import dataclasses

    torch.manual_seed(seed)
    config = dataclasses.replace(config, text_vocab_size=tokenizer.vocab_size)
    return MapDreamModel(config, tokenizer)
