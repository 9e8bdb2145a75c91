"""Dataset statistics of an episode split, and a check of synthetic against real ones.

Why: a synthetic benchmark is only a stand-in for R2R-CE if its episodes look like the real
ones: path lengths, instruction lengths, expert steps and action mix. `split_stats` measures
a split the same way the reference README's table was measured, and `compare_stats` says,
in words, where a synthetic split strays from the reference.

Deciles are `numpy.percentile` at 10, 20, ..., 90 with its default linear interpolation;
every number is rounded to 4 decimals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mapdream.sim.episode import ACTION_NAMES, Action, Episode, EpisodeGT

DISTRIBUTION_KEYS: tuple[str, ...] = ("geodesic_m", "gt_steps", "instruction_words")
DECILE_PERCENTS: tuple[int, ...] = tuple(range(10, 100, 10))
_DIGITS = 4


def _distribution(values: Sequence[float]) -> dict:
    """Mean and the 9 deciles (numpy linear interpolation) of `values`, rounded."""
    arr = np.asarray(values, dtype=float)
    deciles = np.percentile(arr, DECILE_PERCENTS)
    return {
        "mean": round(float(arr.mean()), _DIGITS),
        "deciles": [round(float(d), _DIGITS) for d in deciles],
    }


def split_stats(episodes: Sequence[Episode], gt: Mapping[int, EpisodeGT]) -> dict:
    """Statistics of a split: episode count, three distributions and the gt action mix."""
    if not episodes:
        raise ValueError("split_stats needs at least one episode, got none")
    missing = [ep.episode_id for ep in episodes if ep.episode_id not in gt]
    if missing:
        raise ValueError(f"no ground truth for episode ids {missing[:10]} ({len(missing)} in all)")
    trajectories = [gt[ep.episode_id].actions for ep in episodes]
    counts = np.bincount(
        np.concatenate([np.asarray(a, dtype=int) for a in trajectories]), minlength=len(Action)
    )
    total = int(counts.sum())
    return {
        "episodes": len(episodes),
        "geodesic_m": _distribution([ep.geodesic_distance_m for ep in episodes]),
        "gt_steps": _distribution([len(a) for a in trajectories]),
        "instruction_words": _distribution([len(ep.instruction_text.split()) for ep in episodes]),
        "action_mix": {
            name: round(float(counts[int(Action[name])]) / total, _DIGITS) if total else 0.0
            for name in ACTION_NAMES
        },
    }


def compare_stats(
    synthetic: Mapping, reference: Mapping, mean_tol: float = 0.20, mix_tol_points: float = 5.0
) -> list[str]:
    """Human-readable mismatches of `synthetic` against `reference` stats; empty if they match.

    A mean matches when within `mean_tol` (relative) of the reference mean; an action's
    fraction matches when within `mix_tol_points` percentage points of the reference's.
    """
    failures = []
    for key in DISTRIBUTION_KEYS:
        syn, ref = float(synthetic[key]["mean"]), float(reference[key]["mean"])
        rel = abs(syn - ref) / abs(ref) if ref else (0.0 if syn == ref else float("inf"))
        if rel > mean_tol:
            side = "above" if syn > ref else "below"
            failures.append(
                f"{key}: mean {syn:.2f} is {rel:.0%} {side} the reference mean {ref:.2f} "
                f"(allowed within {mean_tol:.0%})"
            )
    for name in ACTION_NAMES:
        syn = 100.0 * float(synthetic["action_mix"].get(name, 0.0))
        ref = 100.0 * float(reference["action_mix"].get(name, 0.0))
        if abs(syn - ref) > mix_tol_points:
            failures.append(
                f"action_mix.{name}: {syn:.1f}% of actions vs {ref:.1f}% in the reference, "
                f"{abs(syn - ref):.1f} points apart (allowed {mix_tol_points:g} points)"
            )
    return failures
