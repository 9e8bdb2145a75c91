"""The settings of `mapdream-trainer spt` (`SPTConfig`), its --smoke preset, and the model
it trains (`model_config`); checked before anything is read (`check_config`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mapdream.model.config import (
    BEVTokenizerConfig,
    FrameEncoderConfig,
    ModelConfig,
    TransformerConfig,
)
from mapdream_trainer import train_utils as tu

_f = tu.flag  # a config field with its --help text
STAGES = ("tokenizer", "frame", "map", "policy")
VARIANTS = ("map", "no-map", "gt-maps")


@dataclass(frozen=True)
class SPTConfig:
    """Settings of one SPT job. Most fields are a --flag (`mapdream-trainer spt --help`); the
    ones in NOT_FLAGS are the recipe's constants, set in code (the --smoke preset, tests)."""

    data: str = _f(
        "data/samples", "directory of collected samples (manifest.json + shards); several: a,b"
    )
    out: str = _f("runs/spt", "output: state/, metrics.jsonl, plots/, checkpoint/")
    seed: int = _f(0, "seed of initialization, data order and every RNG")
    variant: str = _f("map", "policy input: map (generated maps), no-map, gt-maps")
    batch_size: int = _f(32, "samples per optimizer step per rank")
    map_cache_batch_size: int = _f(256, "samples per forward pass when caching generated maps")
    tokenizer_steps: int = _f(1500, "optimizer steps of the tokenizer stage")
    frame_steps: int = _f(1500, "optimizer steps of the frame stage")
    map_steps: int = _f(2000, "optimizer steps of the map stage")
    policy_steps: int = _f(2000, "optimizer steps of the policy stage")
    tokenizer_lr: float = _f(1e-3, "peak LR of the tokenizer stage")
    frame_lr: float = _f(1e-3, "peak LR of the frame stage")
    map_lr: float = _f(3e-4, "peak LR of the map stage (paper 1e-4 for pretrained Janus-Pro)")
    policy_lr: float = _f(3e-4, "peak LR of the policy stage (paper 1e-5 for pretrained NVILA)")
    scheduled_sampling: float = _f(
        0.25, "share of the map module's input tokens replaced by its own greedy predictions"
        " (a no-grad pass first): the remedy for exposure bias; 0: plain teacher forcing",
    )  # fmt: skip
    pixel_loss_weight: float = _f(
        0.5, "weight of the map stage's pixel-space loss through the frozen BEV decoder"
    )
    map_distance_weight: float = _f(
        5.0, "weight of the distance term in the map stage's pixel loss (the tokenizer's is"
        " 5): the channel that only the instruction can decide",
    )  # fmt: skip
    goal_loss_weight: float = _f(
        0.0, "weight of the map stage's auxiliary goal-direction loss from the map module's"
        " BOS state (trainer/goal_head.py): a gradient only the instruction can explain",
    )  # fmt: skip
    map_goal_weight: float = _f(
        0.0, "weight of a loss on the goal direction that the decoded distance channel of the"
        " module's own free-running map draws near the agent, against the GT map's",
    )  # fmt: skip
    map_start_share: float = _f(
        0.0, "share of the map stage's samples replaced by their rollout's first state: no"
        " history yet, so only the instruction says which way the goal lies",
    )  # fmt: skip
    map_drop_instruction: float = _f(
        0.0, "share of the map stage's samples whose instruction is masked whole (positions"
        " kept): the unconditional map of classifier-free guidance (ModelConfig.map_guidance)",
    )  # fmt: skip
    policy_gt_share: float = _f(
        0.0, "share of the policy stage's samples (variant map) that read the GT map's tokens"
        " instead of the generated map: a map worth reading, so that the policy learns to"
        " read its map at all (it is served generated maps only)",
    )  # fmt: skip
    warmup_steps: int = _f(100, "linear LR warm-up steps (at most a fifth of a stage)")
    min_lr_frac: float = _f(0.1, "the cosine decays to this fraction of the peak LR")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    grad_clip: float = _f(1.0, "clip the global gradient norm to this")
    checkpoint_every: int = _f(500, "save the training state every N steps (and at stage end)")
    log_every: int = _f(10, "write a metrics record every N steps")
    text_tokenizer: str = _f("default", "default (train split text), samples, or a directory")
    text_vocab_size: int = _f(2048, "BPE vocabulary size when the tokenizer is trained here")
    tiny_model: bool = _f(False, "a tiny model (d32 x 2 layers, 4 history frames, 64 codes)")
    device: str = _f("auto", "cpu, cuda or auto")
    precision: str = _f(
        "fp32", "fp32, or bf16: the forward passes that compute the losses under"
        " torch.autocast(--device's type, bfloat16), the weights, gradients and AdamW state"
        " float32, the checkpoint float32 (the janus backbone's SPT only; docs/backbones.md,"
        " GPU recipe)",
    )  # fmt: skip
    threads: int = _f(0, "torch intra-op threads per rank (0: leave torch's default)")
    stop_after_steps: int = _f(0, "save and stop after N steps in this run (0: run to the end)")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no state)")
    init_from: str = _f(
        "", "a run directory whose tokenizer, frame and map stages are done: train only the"
        " policy from its state (how the no-map and GT-map variants share one frame encoder"
        " and map module); without a state, its checkpoint/ (scripts/restore_spt.sh). A janus"
        " checkpoint (init-backbone, convert-official, or a janus SPT run's --out) instead"
        " trains that backbone's map module and policy in one loop: L_Map for --map-steps at"
        " --map-lr, L_Action for --policy-steps at --policy-lr, --batch-size samples a step;"
        " it reads --data --out --seed --log-every --device --threads --precision --smoke and"
        " refuses the other flags (docs/backbones.md, Training the janus backbone)",
    )  # fmt: skip
    init_keep: str = _f(
        "tokenizer,frame,map", "with --init-from: the stages taken from it (their weights, as"
        " done); the later ones train from a fresh start (tokenizer,frame: a new map stage on"
        " its frame encoder)",
    )  # fmt: skip
    init_continue: bool = _f(
        False, "with --init-keep: the later stages start from --init-from's weights instead"
        " (fine-tuning; the model config must then match)",
    )  # fmt: skip
    policy_from: str = _f(
        "", "the policy stage starts from this run's trained policy (its state or checkpoint;"
        " the same model config, but a no-map twin may start from a map policy): e.g. a"
        " policy fine-tuned on a retrained map module's maps",
    )  # fmt: skip
    until: str = _f("policy", "the last stage to train; the checkpoint is written after it")


# set in code, not on the command line: the recipe's constants (docs/training.md)
NOT_FLAGS = (
    "variant", "map_cache_batch_size", "tokenizer_steps", "frame_steps", "tokenizer_lr",
    "frame_lr", "scheduled_sampling", "pixel_loss_weight", "warmup_steps",
    "min_lr_frac", "weight_decay", "grad_clip", "text_tokenizer", "text_vocab_size",
    "tiny_model",
)  # fmt: skip


SMOKE = dict(
    batch_size=8, tokenizer_steps=12, frame_steps=12, map_steps=40, policy_steps=40,
    warmup_steps=5, checkpoint_every=20, log_every=1, text_tokenizer="samples",
    text_vocab_size=400, tiny_model=True, tokenizer_lr=3e-3, frame_lr=3e-3, map_lr=2e-3,
    policy_lr=2e-3, threads=1,
)  # fmt: skip


def model_config(cfg: SPTConfig, frame_px: int, bev_px: int) -> ModelConfig:
    """The model to train: the compact default (or tiny), at the samples' frame and BEV size."""
    mc = ModelConfig()
    if cfg.tiny_model:
        tc = TransformerConfig(d_model=32, n_layers=2, n_heads=2, max_len=160)
        bev = BEVTokenizerConfig(
            codebook_size=64, code_dim=8, channels=(8, 8, 16, 16), vq_warmup_steps=4,
            restart_after=20,
        )  # fmt: skip
        frame = FrameEncoderConfig(channels=(8, 8, 16, 16), current_grid=2, history_grid=2)
        mc = ModelConfig(frame, bev, tc, tc, history_frames=4, instruction_max_tokens=24)
    frame = dataclasses.replace(mc.frame, frame_size_px=frame_px)
    bev = dataclasses.replace(mc.bev, bev_size_px=bev_px)
    return dataclasses.replace(
        mc, frame=frame, bev=bev, use_map=cfg.variant != "no-map", use_poses=True
    )


def init_stages(cfg: SPTConfig) -> list[str]:
    """The stages --init-from supplies (--init-keep), checked: a prefix of STAGES."""
    keep = [s.strip() for s in cfg.init_keep.split(",") if s.strip()]
    if not keep or keep != list(STAGES[: len(keep)]) or "policy" in keep:
        raise ValueError(
            f"--init-keep must be tokenizer, tokenizer,frame or tokenizer,frame,map; "
            f"got {cfg.init_keep!r}"
        )
    return keep


def check_config(cfg: SPTConfig) -> None:
    """Refuse settings that cannot run, before any data is read (ValueError)."""
    if cfg.variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {cfg.variant!r}")
    if cfg.until not in STAGES:
        raise ValueError(f"--until must be one of {STAGES}, got {cfg.until!r}")
    if cfg.init_from:
        init_stages(cfg)
    tu.check_precision(cfg.precision)
    if cfg.precision != "fp32":  # its VQ tokenizer's EMA update breaks under autocast
        raise ValueError(
            f"--precision {cfg.precision} trains the janus backbone only (--init-from a janus "
            "checkpoint): the compact model's SPT runs in fp32"
        )
    for stage in STAGES:
        if getattr(cfg, f"{stage}_steps") < 1:
            raise ValueError(f"--{stage}-steps must be >= 1")
    if not 0.0 <= cfg.policy_gt_share <= 1.0:
        raise ValueError(f"--policy-gt-share must be in [0, 1], got {cfg.policy_gt_share}")
    if cfg.policy_gt_share and cfg.variant != "map":
        raise ValueError("--policy-gt-share mixes GT maps into generated ones: variant map only")
    if not 0.0 <= cfg.map_drop_instruction < 1.0:
        raise ValueError(
            f"--map-drop-instruction must be in [0, 1), got {cfg.map_drop_instruction}"
        )
    if not 0.0 <= cfg.map_start_share <= 1.0:
        raise ValueError(f"--map-start-share must be in [0, 1], got {cfg.map_start_share}")
