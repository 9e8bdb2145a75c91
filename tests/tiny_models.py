"""Tiny model configs and inputs for fast, deterministic tests."""

from __future__ import annotations

import dataclasses

import torch

from mapdream.model.config import (
    BEVTokenizerConfig,
    FrameEncoderConfig,
    ModelConfig,
    TransformerConfig,
)
from mapdream.model.context import StepContext

CORPUS = [
    "walk past the blue sofa and stop next to the fridge in the kitchen",
    "exit the bedroom, turn left and go through the second door on the right",
    "go down the hallway and wait by the green plant in the dining room",
] * 10


def tiny_config(vocab_size: int, **overrides) -> ModelConfig:
    """A model small enough to build and train in milliseconds."""
    tc = TransformerConfig(d_model=32, n_layers=2, n_heads=2, max_len=160)
    cfg = ModelConfig(
        frame=FrameEncoderConfig(
            frame_size_px=32, channels=(8, 8, 16, 16), current_grid=2, history_grid=1
        ),
        bev=BEVTokenizerConfig(
            bev_size_px=96, codebook_size=64, code_dim=8, channels=(8, 8, 16, 16)
        ),
        map_module=tc,
        policy=tc,
        history_frames=4,
        instruction_max_tokens=24,
        text_vocab_size=vocab_size,
    )
    return dataclasses.replace(cfg, **overrides)


def random_context(cfg: ModelConfig, batch: int, seed: int = 0) -> StepContext:
    """A StepContext with random embeddings and a partly padded instruction."""
    g = torch.Generator().manual_seed(seed)
    d = cfg.map_module.d_model
    hs = cfg.history_frames * cfg.frame.history_grid**2
    instr = torch.randint(9, cfg.text_vocab_size, (batch, cfg.instruction_max_tokens), generator=g)
    instr_mask = torch.ones(batch, cfg.instruction_max_tokens, dtype=torch.bool)
    instr_mask[:, cfg.instruction_max_tokens // 2 :] = False
    history_mask = torch.ones(batch, hs, dtype=torch.bool)
    history_mask[0, hs // 2 :] = False
    return StepContext(
        instr,
        instr_mask,
        torch.randn(batch, hs, d, generator=g),
        history_mask,
        torch.randn(batch, cfg.frame.current_grid**2, d, generator=g),
    )
