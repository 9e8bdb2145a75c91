"""Stage 2's objective: the paper's rewards and its clipped GRPO loss over both modules.

Paper ("Reinforcement Fine-tuning"): a group of G samples from one start state; each sample
is a map M (BEV tokens from the map module) and an action chunk a (tokens from the policy
conditioned on M). Rewards are verifiable: the action reward counts the longest prefix of
the chunk that matches the expert's chunk a*, the format reward is 1 for a well-formed
chunk. Advantages are rewards normalized within the group, and the importance ratio of a
sample is the product of the policy's and the map module's ratios, so one clipped surrogate
trains both: the navigation reward reaches the map through its own log-probabilities.

Everything here is plain tensor code with no model inside, so it can be checked against
reference GRPO implementations (DeepSeekMath's GRPO, TRL's `GRPOTrainer`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

ADVANTAGE_EPS = 1e-4  # added to the group's std, as TRL does


@dataclass(frozen=True)
class ChunkReward:
    """The reward of one action chunk, and its parts."""

    action: float  # sum_i prod_{j<=i} 1[a_j == a*_j], in 0..N
    # 1 for a well-formed answer, else 0: the compact model's N actions then its end token,
    # a text policy's answer that parses (`valid`, whichever the backbone)
    format: float

    @property
    def total(self) -> float:
        return self.action + self.format


def chunk_reward(actions: Sequence[int], expert: Sequence[int], valid: bool) -> ChunkReward:
    """The paper's reward of a chunk against the expert's chunk a* (both habitat ids).

    A malformed chunk is scored on the actions that could be read from it (their prefix);
    positions it lacks count as wrong. a* is what one answer of the model holds
    (`RFTModel.encode_actions`): 3 actions for the compact model, up to 9 primitive
    actions in 3 text segments for the janus one, so the action reward is in 0..len(a*).
    """
    action = 0
    for a, e in zip(actions, expert, strict=False):
        if int(a) != int(e):
            break
        action += 1
    return ChunkReward(float(action), 1.0 if valid else 0.0)


def group_advantages(
    rewards: torch.Tensor, group_size: int, sample_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """(r - mean) / (std + 1e-4) within each group of `group_size` consecutive samples.

    The std is the unbiased one (as `torch.std`); masked-out samples neither count in
    their group's statistics nor get an advantage; a group of identical rewards, or with one
    sample left, gets zero advantage.
    """
    if rewards.ndim != 1 or rewards.numel() % group_size:
        raise ValueError(
            f"rewards must be 1-D with a multiple of group_size={group_size} entries, "
            f"got shape {tuple(rewards.shape)}"
        )
    r = rewards.float().view(-1, group_size)
    m = torch.ones_like(r) if sample_mask is None else sample_mask.float().view(-1, group_size)
    n = m.sum(1, keepdim=True)
    mean = (r * m).sum(1, keepdim=True) / n.clamp(min=1)
    var = (((r - mean) * m) ** 2).sum(1, keepdim=True) / (n - 1).clamp(min=1)
    adv = (r - mean) / (var.sqrt() + ADVANTAGE_EPS)
    adv = torch.where(n > 1, adv, torch.zeros_like(adv)) * m
    return adv.view(-1)


def _masked_sum(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum(-1)


def grpo_objective(
    policy_logp: torch.Tensor,
    policy_logp_old: torch.Tensor,
    policy_mask: torch.Tensor,
    map_logp: torch.Tensor | None,
    map_logp_old: torch.Tensor | None,
    map_mask: torch.Tensor | None,
    rewards: torch.Tensor,
    group_size: int,
    clip_eps: float = 0.28,
    kl_coef: float = 0.0,
    policy_logp_ref: torch.Tensor | None = None,
    map_logp_ref: torch.Tensor | None = None,
    sample_mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The clipped GRPO loss of a batch of groups, with the joint map-and-policy ratio.

    For sample b with advantage A_b (`group_advantages`) and

        log rho_b = sum_t m^pi_bt (log pi_new - log pi_old) + sum_t m^M_bt (log G_new - log G_old)

    (so rho_b = rho^pi_b * rho^M_b), the loss is

        L = mean_b [ -min(rho_b A_b, clip(rho_b, 1 - eps, 1 + eps) A_b) + beta KL_b ]

    over the samples in `sample_mask`, where KL_b is the k3 estimate
    exp(ref - new) - (ref - new) - 1 averaged over b's tokens of both modules (only when
    beta = kl_coef > 0; then the reference log-probs are required).

    Args:
        policy_logp, policy_logp_old, policy_mask: (B, Tp) per-token log-probs of the action
            chunk under the policy being trained and under the policy that sampled it, and
            which tokens count.
        map_logp, map_logp_old, map_mask: (B, Tm) the same for the BEV tokens, or all None
            (a frozen map module, or the no-map policy: its ratio is then 1).
        rewards: (B,) total rewards; samples of a group are `group_size` consecutive rows.
        sample_mask: (B,) samples that exist (a rollout that already ended has none).
    Returns:
        The loss (a scalar with gradients through the new log-probs) and floats:
        `loss`, `clip_frac` (share of samples whose clipped term is the active one),
        `approx_kl` (k3 estimate of KL(old || new) per token), `ratio_mean`, `adv_abs_mean`,
        and `kl_ref` when kl_coef > 0.
    """
    if clip_eps <= 0 or kl_coef < 0:
        raise ValueError(f"need clip_eps > 0 and kl_coef >= 0, got {clip_eps}, {kl_coef}")
    if (map_logp is None) != (map_logp_old is None) or (map_logp is None) != (map_mask is None):
        raise ValueError("pass map_logp, map_logp_old and map_mask together, or none of them")
    b = rewards.shape[0]
    valid = torch.ones(b, dtype=torch.bool) if sample_mask is None else sample_mask.bool()
    valid = valid.to(rewards.device)
    pm = policy_mask.float()
    log_ratio_tok = [(policy_logp - policy_logp_old, pm)]
    if map_logp is not None:
        log_ratio_tok.append((map_logp - map_logp_old, map_mask.float()))
    log_ratio = sum(_masked_sum(d, m) for d, m in log_ratio_tok)
    ratio = torch.exp(log_ratio)
    adv = group_advantages(rewards, group_size, valid).to(ratio.dtype)
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1 - clip_eps, 1 + clip_eps) * adv
    per_sample = -torch.minimum(unclipped, clipped)
    stats: dict[str, float] = {}
    n_tokens = sum(m.sum(-1) for _, m in log_ratio_tok).clamp(min=1)  # (B,)
    if kl_coef > 0:
        if policy_logp_ref is None or (map_logp is not None and map_logp_ref is None):
            raise ValueError("kl_coef > 0 needs the reference model's log-probs")
        refs = [(policy_logp_ref - policy_logp, pm)]
        if map_logp is not None:
            refs.append((map_logp_ref - map_logp, map_mask.float()))
        kl = sum(_masked_sum(torch.exp(d) - d - 1, m) for d, m in refs) / n_tokens
        per_sample = per_sample + kl_coef * kl
        stats["kl_ref"] = float(kl.detach()[valid].mean()) if valid.any() else 0.0
    w = valid.to(per_sample.dtype)
    loss = (per_sample * w).sum() / w.sum().clamp(min=1)
    with torch.no_grad():
        active = ((ratio > 1 + clip_eps) & (adv > 0)) | ((ratio < 1 - clip_eps) & (adv < 0))
        # k3 of KL(old || new) per token: exp(new - old) - (new - old) - 1 >= 0
        k3 = sum(_masked_sum(torch.exp(d) - d - 1, m) for d, m in log_ratio_tok) / n_tokens
        k = max(int(valid.sum()), 1)
        stats |= {
            "loss": float(loss.detach()),
            "clip_frac": float((active & valid).sum()) / k,
            "approx_kl": float(k3[valid].sum()) / k,
            "ratio_mean": float(ratio[valid].sum()) / k,
            "adv_abs_mean": float(adv.abs()[valid].sum()) / k,
        }
    return loss, stats
