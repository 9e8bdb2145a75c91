"""Where an SPT run starts: its instruction tokenizer, and the weights it takes from
another run (`--init-from`, `--policy-from`), checked against the model it trains."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from mapdream.backbones.registry import COMPACT, backbone_of
from mapdream.model.config import ModelConfig
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.text_tokenizer import TextTokenizer, train_default_tokenizer
from mapdream_trainer import train_utils as tu
from mapdream_trainer.sample_table import SampleTable
from mapdream_trainer.spt_config import STAGES, SPTConfig
from mapdream_trainer.spt_stage import TRAINABLE


def text_tokenizer(cfg: SPTConfig, d: tu.Dist, table: SampleTable) -> TextTokenizer:
    """The instruction tokenizer: loaded from --out (resume) or a directory, or trained once."""
    where = Path(cfg.out) / "text_tokenizer"
    if cfg.init_from:  # the source run's tokenizer, copied so that this run stands alone
        if d.is_main and not (where / "tokenizer.json").is_file():
            TextTokenizer.load(_source_tokenizer_dir(cfg.init_from)).save(where)
        tu.barrier()
        return TextTokenizer.load(where)
    if cfg.text_tokenizer not in ("default", "samples"):
        return TextTokenizer.load(cfg.text_tokenizer)
    if d.is_main and not (where / "tokenizer.json").is_file():
        if cfg.text_tokenizer == "default":
            tok = train_default_tokenizer(cfg.text_vocab_size)
        else:
            texts = table.instructions
            tok = TextTokenizer.train(texts, cfg.text_vocab_size)
        where.mkdir(parents=True, exist_ok=True)
        tok.save(where)
    tu.barrier()
    return TextTokenizer.load(where)


def stage_prefixes(stages: list[str]) -> tuple[str, ...]:
    """The state-dict prefixes of the weights that `stages` train."""
    return tuple(f"{name}." for stage in stages for name in TRAINABLE[stage])


def same_weights(saved: dict, config: ModelConfig) -> bool:
    """Whether a run's saved model config (a dict, maybe from before a field existed) is
    `config` but for how maps are decoded (map_guidance) and its stop gate (a component SPT
    neither trains nor carries over: `stop-gate --gate-from` puts it back): the same weights
    fit both."""
    ours = {name: getattr(config, name) for name in ("map_guidance", *ModelConfig.GATE_FIELDS)}
    return dataclasses.replace(ModelConfig.from_dict(saved), **ours) == config


def init_weights(
    run: str, config: ModelConfig, keep: list[str], everything: bool = False
) -> dict[str, torch.Tensor]:
    """The weights of the `keep` stages of a run whose map stage is done (`everything`: all
    but the policy's, to fine-tune the later stages: --init-continue).

    The policy is left as `build_model` made it, so a variant's policy trains from the same
    start as the source run's did; so are the later stages' modules unless `everything`.
    """
    weights, their_config, _ = _source_weights(run)
    if not same_weights({**their_config, "use_map": config.use_map}, config):
        raise ValueError(f"--init-from {run}: saved with another model config")
    shared = ("bev_tokenizer.", "frame_encoder.", "map_module.")
    if not everything:
        shared = stage_prefixes(keep)
    return {k: v for k, v in weights.items() if k.startswith(shared)}


def policy_weights(run: str, config: ModelConfig) -> dict[str, torch.Tensor]:
    """The trained policy of a run (--policy-from), checked against `config`. Whether it
    read a map does not matter: its weights are the same either way, so a no-map twin can
    start where a map policy did."""
    weights, their_config, their_done = _source_weights(run, "--policy-from")
    if "policy" not in their_done:
        raise ValueError(f"--policy-from {run}: its policy stage is not done")
    if not same_weights({**their_config, "use_map": config.use_map}, config):
        raise ValueError(f"--policy-from {run}: saved with another model config")
    return {k: v for k, v in weights.items() if k.startswith(stage_prefixes(["policy"]))}


def _source_weights(
    run: str, flag: str = "--init-from"
) -> tuple[dict[str, torch.Tensor], dict, list[str]]:
    """(state dict, model config, stages done) of a run (`flag`): its training state,
    or, where the state is gone (a model restored from git by scripts/restore_spt.sh), its
    checkpoint, taken as fully trained."""
    state = tu.load_state(Path(run) / "state")
    if state is not None:
        files, scalars = state
        if not {"tokenizer", "frame", "map"} <= set(scalars["done"]):
            done = scalars["done"]
            raise ValueError(f"{flag} {run}: its map stage is not done (done: {done})")
        return files["model.safetensors"], scalars["model_config"], list(scalars["done"])
    checkpoint = Path(run) / "checkpoint"
    if not (checkpoint / "manifest.json").is_file():
        raise FileNotFoundError(f"{flag} {run}: neither {run}/state nor {checkpoint}")
    backbone = backbone_of(checkpoint)
    if backbone != COMPACT:  # spt's stages train the compact model's components
        raise ValueError(
            f"{flag} {run} is a {backbone} checkpoint: the compact stages cannot start from "
            "it (a janus checkpoint trains with `spt --init-from` alone, docs/backbones.md)"
        )
    model = MapDreamModel.load(checkpoint)
    return model.state_dict(), json.loads(model.config.to_json()), list(STAGES)


def _source_tokenizer_dir(run: str) -> Path:
    """Where an --init-from run keeps its instruction tokenizer (see _source_weights)."""
    for where in (Path(run) / "text_tokenizer", Path(run) / "checkpoint"):
        if (where / "tokenizer.json").is_file():
            return where
    raise FileNotFoundError(f"--init-from {run}: neither {run}/state nor {run}/checkpoint")
