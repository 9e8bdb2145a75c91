"""The GRPO objective and rewards against hand-computed values and a per-sample reference."""

from __future__ import annotations

import math

import pytest
import torch

from mapdream_trainer.grpo import (
    ADVANTAGE_EPS,
    chunk_reward,
    group_advantages,
    grpo_objective,
)

FWD, LEFT, RIGHT, STOP = 1, 2, 3, 0


@pytest.mark.parametrize(
    ("actions", "expert", "valid", "action", "fmt"),
    [
        ((FWD, FWD, LEFT), (FWD, FWD, LEFT), True, 3.0, 1.0),
        ((FWD, LEFT, LEFT), (FWD, FWD, LEFT), True, 1.0, 1.0),  # later matches do not count
        ((LEFT, FWD, LEFT), (FWD, FWD, LEFT), True, 0.0, 1.0),
        ((FWD,), (FWD, FWD, LEFT), False, 1.0, 0.0),  # malformed: scored on its prefix
        ((), (STOP, STOP, STOP), False, 0.0, 0.0),
        ((STOP, STOP, STOP), (STOP, STOP, STOP), True, 3.0, 1.0),
    ],
)
def test_chunk_reward_is_the_longest_correct_prefix_plus_format(
    actions, expert, valid, action, fmt
):
    r = chunk_reward(actions, expert, valid)
    assert (r.action, r.format, r.total) == (action, fmt, action + fmt)


def test_group_advantages_by_hand():
    rewards = torch.tensor([1.0, 3.0, 2.0, 2.0, 0.0, 1.0, 2.0, 5.0])
    adv = group_advantages(rewards, group_size=2)
    s = math.sqrt(2.0)  # unbiased std of (1, 3)
    expected = [-1 / (s + ADVANTAGE_EPS), 1 / (s + ADVANTAGE_EPS), 0.0, 0.0]
    torch.testing.assert_close(adv[:4], torch.tensor(expected))
    adv4 = group_advantages(rewards, group_size=4)
    g = torch.tensor([1.0, 3.0, 2.0, 2.0])
    torch.testing.assert_close(adv4[:4], (g - 2.0) / (g.std() + ADVANTAGE_EPS))


def test_identical_rewards_and_lone_samples_get_zero_advantage():
    assert group_advantages(torch.full((8,), 3.0), 4).abs().max() == 0
    mask = torch.tensor([True, False, False, False])  # one sample left in its group
    assert group_advantages(torch.tensor([4.0, 0.0, 1.0, 2.0]), 4, mask).abs().max() == 0


def test_masked_samples_do_not_count_in_their_group():
    rewards = torch.tensor([1.0, 3.0, 100.0])
    mask = torch.tensor([True, True, False])
    adv = group_advantages(rewards, 3, mask)
    s = math.sqrt(2.0)
    torch.testing.assert_close(adv, torch.tensor([-1 / (s + ADVANTAGE_EPS), 1 / (s + 1e-4), 0]))


def test_group_size_must_divide_the_batch():
    with pytest.raises(ValueError, match="multiple of group_size"):
        group_advantages(torch.zeros(5), 2)


def _reference_loss(log_ratios, advantages, eps, mask):
    """PPO/GRPO's clipped surrogate, one sample at a time in plain floats."""
    total, n = 0.0, 0
    for lr, a, m in zip(log_ratios, advantages, mask, strict=True):
        if not m:
            continue
        rho = math.exp(lr)
        total += -min(rho * a, min(max(rho, 1 - eps), 1 + eps) * a)
        n += 1
    return total / n


def _objective(policy_new, map_new, rewards, g, **kw):
    b = policy_new.shape[0]
    return grpo_objective(
        policy_new, torch.zeros_like(policy_new), torch.ones_like(policy_new),
        map_new, None if map_new is None else torch.zeros_like(map_new),
        None if map_new is None else torch.ones_like(map_new),
        rewards, g, sample_mask=kw.pop("sample_mask", torch.ones(b, dtype=torch.bool)), **kw,
    )  # fmt: skip


def test_clipping_boundaries_by_hand():
    """Group 1: rewards (1, 3) -> A = -/+ 1/sqrt(2); both samples' log-ratio is 0.5."""
    rewards = torch.tensor([1.0, 3.0, 2.0, 2.0])
    policy_new = torch.tensor([[0.5, 0, 0, 0], [0.5, 0, 0, 0], [0.2, 0, 0, 0], [-0.3, 0, 0, 0]])
    policy_new.requires_grad_(True)
    loss, stats = _objective(policy_new, None, rewards, 2, clip_eps=0.28)
    a = 1 / (math.sqrt(2.0) + ADVANTAGE_EPS)
    rho = math.exp(0.5)
    # A < 0, rho > 1 + eps: the unclipped term is the min (the loss keeps pushing it down);
    # A > 0, rho > 1 + eps: the clipped term is the min, constant: no gradient
    expected = (rho * a - 1.28 * a + 0 + 0) / 4
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert stats["clip_frac"] == pytest.approx(0.25)
    loss.backward()
    grad = policy_new.grad
    assert grad[0, 0].item() == pytest.approx(rho * a / 4, rel=1e-5)  # d/dlogp of rho * (-A)
    assert grad[1].abs().max().item() == 0.0  # clipped
    assert grad[2:].abs().max().item() == 0.0  # zero advantage


def test_inside_the_clip_range_the_loss_is_the_plain_surrogate_and_matches_the_reference():
    g = torch.Generator().manual_seed(0)
    rewards = torch.randint(0, 5, (12,), generator=g).float()
    policy_new = torch.randn(12, 4, generator=g) * 0.05
    map_new = torch.randn(12, 36, generator=g) * 0.05
    mask = torch.ones(12, dtype=torch.bool)
    mask[5] = False
    loss, _ = _objective(policy_new, map_new, rewards, 4, clip_eps=0.28, sample_mask=mask)
    log_ratio = (policy_new.sum(1) + map_new.sum(1)).tolist()
    adv = group_advantages(rewards, 4, mask).tolist()
    assert loss.item() == pytest.approx(_reference_loss(log_ratio, adv, 0.28, mask), rel=1e-5)


def test_the_ratio_is_the_product_of_the_policy_and_map_ratios():
    rewards = torch.tensor([0.0, 1.0, 4.0, 2.0])
    policy_new = torch.tensor([[0.1, 0.2, 0, 0], [0.4, 0, 0, 0], [-0.2, 0, 0, 0], [0.0] * 4])
    map_new = torch.tensor([[0.3, -0.1], [0.0, 0.0], [-0.5, 0.1], [0.2, 0.2]])
    joint, stats = _objective(policy_new, map_new, rewards, 4)
    # all the log-ratio moved onto the policy's tokens: the same loss
    merged = policy_new.clone()
    merged[:, 0] += map_new.sum(1)
    alone, _ = _objective(merged, None, rewards, 4)
    assert joint.item() == pytest.approx(alone.item(), rel=1e-6)
    rho = torch.exp(policy_new.sum(1) + map_new.sum(1))
    assert stats["ratio_mean"] == pytest.approx(rho.mean().item(), rel=1e-6)


def test_masked_tokens_do_not_enter_the_ratio():
    rewards = torch.tensor([0.0, 2.0])
    policy_new = torch.tensor([[0.1, 9.0], [0.2, -9.0]])
    mask = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    zeros = torch.zeros_like(policy_new)
    loss, _ = grpo_objective(policy_new, zeros, mask, None, None, None, rewards, 2)
    ref, _ = _objective(policy_new[:, :1], None, rewards, 2)
    assert loss.item() == pytest.approx(ref.item(), rel=1e-6)


def test_at_ratio_one_the_loss_is_zero_and_the_kl_is_zero():
    rewards = torch.tensor([0.0, 1.0, 3.0, 4.0])
    loss, stats = _objective(torch.zeros(4, 4), torch.zeros(4, 36), rewards, 4)
    assert loss.item() == pytest.approx(0.0, abs=1e-6)  # advantages sum to zero in a group
    assert stats["approx_kl"] == pytest.approx(0.0, abs=1e-9)
    assert stats["clip_frac"] == 0.0


def test_reference_kl_by_hand_and_its_requirements():
    rewards = torch.tensor([1.0, 1.0])  # zero advantage: the loss is the KL term alone
    new = torch.tensor([[0.0], [0.0]])
    ref = torch.tensor([[0.5], [-0.5]])
    loss, stats = grpo_objective(
        new, new.clone(), torch.ones_like(new), None, None, None, rewards, 2,
        kl_coef=0.1, policy_logp_ref=ref,
    )  # fmt: skip
    k3 = [math.exp(d) - d - 1 for d in (0.5, -0.5)]
    assert stats["kl_ref"] == pytest.approx(sum(k3) / 2, rel=1e-5)
    assert loss.item() == pytest.approx(0.1 * sum(k3) / 2, rel=1e-5)
    with pytest.raises(ValueError, match="reference"):
        grpo_objective(new, new, torch.ones_like(new), None, None, None, rewards, 2, kl_coef=0.1)


def test_bad_arguments_are_refused():
    x = torch.zeros(2, 3)
    with pytest.raises(ValueError, match="together"):
        grpo_objective(x, x, x, x, None, None, torch.zeros(2), 2)
    with pytest.raises(ValueError, match="clip_eps"):
        grpo_objective(x, x, x, None, None, None, torch.zeros(2), 2, clip_eps=0.0)
