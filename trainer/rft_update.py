"""Stage 2's update: the GRPO steps on one batch of rollouts, and what the batch measured.

`JointLogprobs` replays a `RolloutBatch` with teacher forcing through both modules (the
map module's BEV tokens, then the policy's action tokens on those maps): what DDP wraps,
and what the optional reference model (`kl_coef`) computes too. `update` takes the
`updates_per_batch` clipped steps of `grpo.grpo_objective` on it (under bf16 autocast
with --precision bf16; the log-probs themselves are float32, and `first_ratio_dev_max`
reports how far the first replay is from the sampled log-probs); `batch_stats` sums what
the metrics report (rewards and their parts, entropies, ended rollouts) for an all-reduce.
Only the modules' contracts are called (`map_module.logprobs`, `bev_tokenizer.embed_codes`,
`policy.logprobs`), so every backbone trains through the same code; the action tokens that
count are the batch's `action_mask` (a text policy's answers differ in length).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import torch
from torch import nn

from mapdream.model.interfaces import RFTModel
from mapdream_trainer import train_utils as tu
from mapdream_trainer.grpo import grpo_objective
from mapdream_trainer.rft_rollouts import RolloutBatch

if TYPE_CHECKING:
    from mapdream_trainer.rft import RFTConfig


class JointLogprobs(nn.Module):
    """Teacher-forced log-probs of a rollout batch under both modules (what DDP wraps)."""

    def __init__(self, model: RFTModel, cfg: RFTConfig) -> None:
        super().__init__()
        self.model, self.cfg = model, cfg

    def forward(self, batch: RolloutBatch) -> tuple[torch.Tensor, torch.Tensor | None]:
        m, cfg = self.model, self.cfg
        map_lp = codes = None
        if batch.map_tokens is not None:
            if not cfg.freeze_map:
                map_lp = m.map_module.logprobs(batch.ctx, batch.map_tokens, cfg.map_temperature)
            with torch.no_grad():
                codes = m.bev_tokenizer.embed_codes(batch.map_tokens)
        if cfg.freeze_policy:
            return batch.action_logp_old, map_lp  # frozen: its ratio is exactly 1
        policy_lp = m.policy.logprobs(batch.ctx, codes, batch.action_tokens, cfg.policy_temperature)
        return policy_lp, map_lp


def _moved(value, device: torch.device):
    """A tensor, or a list of them (a janus context's per-row fields), on `device`; anything
    else (None, words) as it is."""
    if isinstance(value, torch.Tensor):
        return value.to(device)
    if isinstance(value, list) and value and isinstance(value[0], torch.Tensor):
        return [v.to(device) for v in value]
    return value


def to_device(batch: RolloutBatch, device: torch.device) -> RolloutBatch:
    """The batch with its tensors (its contexts' too, whichever dataclass) on `device`."""
    if device.type == "cpu":
        return batch
    moved = {f.name: _moved(getattr(batch, f.name), device) for f in dataclasses.fields(batch)}
    ctx = batch.ctx
    fields = {f.name: _moved(getattr(ctx, f.name), device) for f in dataclasses.fields(ctx)}
    moved["ctx"] = dataclasses.replace(ctx, **fields)
    return RolloutBatch(**moved)


def update(
    loss_fn: nn.Module,
    ref: JointLogprobs | None,
    opt: torch.optim.Optimizer,
    params: list[torch.Tensor],
    batch: RolloutBatch,
    cfg: RFTConfig,
) -> dict[str, float]:
    """`updates_per_batch` clipped GRPO steps on one batch; the last update's statistics."""
    device = params[0].device if params else torch.device("cpu")
    ref_lp = (None, None)
    if ref is not None:
        with torch.no_grad(), tu.autocast(cfg.precision, device):
            ref_lp = ref(batch)
    stats: dict[str, float] = {}
    first_dev = 0.0
    for k in range(cfg.updates_per_batch):
        with tu.autocast(cfg.precision, device):  # log-probs come out float32 (the modules')
            policy_lp, map_lp = loss_fn(batch)
        has_map = map_lp is not None
        if k == 0:  # before any step on this batch: float error only (bf16: ~1e-3 on tiny)
            first_dev = ratio_deviation(policy_lp, map_lp, batch)
        loss, stats = grpo_objective(
            policy_lp,
            batch.action_logp_old,
            batch.action_mask,
            map_lp,
            batch.map_logp_old if has_map else None,
            torch.ones_like(batch.map_logp_old) if has_map else None,
            batch.rewards,
            batch.group_size,
            cfg.clip_eps,
            cfg.kl_coef,
            ref_lp[0],
            ref_lp[1] if has_map else None,
            batch.sample_mask,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        stats["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
        opt.step()
    return stats | {"first_ratio_dev_max": first_dev}


@torch.no_grad()
def ratio_deviation(
    policy_lp: torch.Tensor, map_lp: torch.Tensor | None, batch: RolloutBatch
) -> float:
    """max |rho - 1| over the batch's samples, rho = exp(sum of both modules' new - old
    log-probs over their counted tokens): at a batch's first update, how far the replayed
    log-probs are from the sampled ones (the KV-cached and the full pass round differently)."""
    mask = batch.action_mask.float()
    log_ratio = ((policy_lp - batch.action_logp_old) * mask).sum(1)
    if map_lp is not None:
        log_ratio = log_ratio + (map_lp - batch.map_logp_old).sum(1)
    dev = (log_ratio.float().exp() - 1).abs()[batch.sample_mask.bool()]
    return float(dev.max()) if dev.numel() else 0.0


BATCH_STATS = (
    "samples", "reward", "action_reward", "format_reward", "policy_entropy", "map_entropy",
    "rollouts_ended", "stops_at_goal", "progress_reward",
)  # fmt: skip
COUNTS = ("samples", "rollouts_ended", "stops_at_goal")  # reported as sums, the rest per sample


def batch_stats(batch: RolloutBatch) -> torch.Tensor:
    """The sums named by `BATCH_STATS`, to all-reduce: (len(BATCH_STATS),) float64."""
    v, m = batch.sample_mask.float(), batch.action_mask.float()
    per_token = (batch.action_logp_old * m).sum(1) / m.sum(1).clamp(min=1)  # the answer's
    pol_h = -(per_token * v).sum()
    map_h = 0.0 if batch.map_logp_old is None else -(batch.map_logp_old.mean(1) * v).sum()
    return torch.tensor(
        [
            float(v.sum()),
            float((batch.rewards * v).sum()),
            float((batch.action_reward * v).sum()),
            float((batch.format_reward * v).sum()),
            float(pol_h),
            float(map_h),
            batch.rollouts_ended,
            batch.stops_at_goal,
            float((batch.progress_reward * v).sum()),
        ],
        dtype=torch.float64,
    )


def step_record(sums: list[float]) -> dict:
    """A metrics record's statistics from the all-reduced `batch_stats` sums: the counts as
    they are, the rest per sample (`format_valid_rate`: the format reward's mean)."""
    n = max(sums[0], 1.0)
    rec = {k: int(v) if k in COUNTS else v / n for k, v in zip(BATCH_STATS, sums, strict=True)}
    return rec | {"format_valid_rate": rec["format_reward"]}
