"""The probe's figures as pure functions of arrays (`mapdream-trainer probe`, issue 17).

Each function is one figure's exact definition, so the tests can check it on hand-built
inputs and `probe.py` only gathers states and calls these. Maps are uint8 BEV images
(B, S, S, 3) in the GT code space of `mapdream.sim.bev` (occupancy 0/128/255, distance
128 + 127 * (d_agent - d) / 5 m clipped to 1..255 with 0 = not traversable, landmark 0/255).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence

import numpy as np
import torch

from mapdream.model.bev_tokenizer import bev_occupancy_class
from mapdream.model.context import StepContext
from mapdream.sim.bev_codes import OBSERVED_FREE

# StepContext fields by input, by name prefix: a new field (e.g. `history_pose`) joins its
# input without a change here
INPUT_PREFIXES = {"instruction": "instr", "current": "current", "history": "history"}
GOAL_RADIUS_M = 2.5  # the goal direction looks at traversable pixels this close to the agent
GOAL_TOP_FRACTION = 0.05  # ... and at the brightest 5% of their distance values
WITHIN_DEG = 45.0


def donor_rows(episode_ids: Sequence[int], seed: int) -> np.ndarray:
    """For each row, the row of another episode whose inputs it is given: (n,) int.

    A derangement that never pairs two rows of one episode: rows grouped by episode
    (episodes, and rows within each, in a seeded order), and position i takes position
    i + m (mod n), m the largest episode's row count; positions m apart never share an
    episode when m <= n / 2. When one episode holds more rows than all others together no
    such permutation exists, and each episode's rows take the next episode's rows in turn.

    Raises:
        ValueError: fewer than two episodes.
    """
    ids = np.asarray(episode_ids)
    rng = np.random.default_rng(seed)
    episodes = rng.permutation(np.unique(ids))
    if len(episodes) < 2:
        raise ValueError(f"swapping inputs needs states of 2 or more episodes, got {len(episodes)}")
    groups = [rng.permutation(np.flatnonzero(ids == e)) for e in episodes]
    order = np.concatenate(groups)
    m = max(len(g) for g in groups)
    donor = np.empty(len(ids), dtype=np.int64)
    if 2 * m <= len(ids):
        donor[order] = np.roll(order, -m)
    else:
        for k, rows in enumerate(groups):
            nxt = groups[(k + 1) % len(groups)]
            donor[rows] = nxt[np.arange(len(rows)) % len(nxt)]
    return donor


def swap_input(ctx: StepContext, donor: StepContext, prefix: str) -> StepContext:
    """`ctx` with every field whose name starts with `prefix` taken from `donor`."""
    names = [f.name for f in dataclasses.fields(ctx) if f.name.startswith(prefix)]
    if not names:
        raise ValueError(f"StepContext has no field starting with {prefix!r}")
    return dataclasses.replace(ctx, **{n: getattr(donor, n) for n in names})


def drop_history(ctx: StepContext) -> StepContext:
    """`ctx` with no history: every history*mask field all False (the model sees none)."""
    names = [
        f.name
        for f in dataclasses.fields(ctx)
        if f.name.startswith(INPUT_PREFIXES["history"]) and f.name.endswith("mask")
    ]
    return dataclasses.replace(ctx, **{n: torch.zeros_like(getattr(ctx, n)) for n in names})


def input_variants(ctx: StepContext, donor: StepContext) -> dict[str, StepContext]:
    """The probe's inputs: as served, each input from the donor rows, and no history."""
    out = {"as_served": ctx}
    out |= {name: swap_input(ctx, donor, p) for name, p in INPUT_PREFIXES.items()}
    out["no_history"] = drop_history(ctx)
    return out


def pixel_sets(gt: np.ndarray, view: np.ndarray) -> dict[str, np.ndarray]:
    """Per state, which pixels are in each set: (B, S, S) bool each.

    current: observed from the current pose alone (`view`, a BEV of that pose's view only);
    history_only: observed in the GT map but not from the current pose; observed: both;
    unobserved: GT occupancy 128.
    """
    observed = gt[..., 0] != 128
    current = view[..., 0] != 128
    return {
        "current": current,
        "history_only": observed & ~current,
        "observed": observed,
        "unobserved": ~observed,
    }


def observed_patches(gt: np.ndarray, grid: int) -> np.ndarray:
    """Per state, which of the map's `grid` x `grid` token patches (row-major, the
    tokenizer's order) have more than half their pixels observed in the GT map: (B, grid^2)."""
    b, s = gt.shape[:2]
    if s % grid:
        raise ValueError(f"a {s} px map does not split into {grid} x {grid} patches")
    p = s // grid
    observed = (gt[..., 0] != 128).reshape(b, grid, p, grid, p).mean(axis=(2, 4))
    return (observed > 0.5).reshape(b, grid * grid)


def pixel_metrics(pred: np.ndarray, gt: np.ndarray, where: np.ndarray) -> dict[str, float | None]:
    """Decoded-map quality over the pixels `where` (B, S, S), pooled over the batch.

    occupancy_accuracy: 3-class agreement, classes by `bev_occupancy_class` (blocked <= 64,
    unobserved 65..191, free >= 192); distance_mae: mean |pred - gt| / 255 of the distance
    channel where GT is traversable (GT distance > 0); landmark_iou: IoU of the pixels >= 128.
    `pred` may be one map (1, S, S, 3) for all rows. None where a figure has no pixels.
    """
    occ_ok = _occupancy_class(pred) == _occupancy_class(gt)  # (B, S, S), pred broadcast
    pred = np.broadcast_to(pred, gt.shape)
    trav = where & (gt[..., 1] > 0)
    err = np.abs(pred[..., 1].astype(np.float64) - gt[..., 1]) / 255.0
    lm_p, lm_t = pred[..., 2] >= 128, gt[..., 2] >= 128
    union = int(((lm_p | lm_t) & where).sum())
    return {
        "pixels": int(where.sum()),
        "occupancy_accuracy": float(occ_ok[where].mean()) if where.any() else None,
        "distance_mae": float(err[trav].mean()) if trav.any() else None,
        "landmark_iou": int((lm_p & lm_t & where).sum()) / union if union else None,
    }


def _occupancy_class(bev: np.ndarray) -> np.ndarray:
    return bev_occupancy_class(torch.from_numpy(np.array(bev))).numpy()


def goal_direction_deg(distance: np.ndarray, m_per_px: float) -> float | None:
    """Where the distance channel says the goal lies: degrees from straight ahead (+ right).

    The agent is at the image centre facing up. Among the traversable pixels (value > 0)
    within GOAL_RADIUS_M of it, take those whose value is in the top GOAL_TOP_FRACTION
    (>= that quantile: brightest = closest to the goal); the direction is from the centre
    to their centroid. None when no pixel qualifies (or the centroid is the centre).
    """
    s = distance.shape[0]
    v, u = np.mgrid[0:s, 0:s] + 0.5  # pixel centres
    right, ahead = u - s / 2, s / 2 - v
    near = (np.hypot(right, ahead) * m_per_px <= GOAL_RADIUS_M) & (distance > 0)
    if not near.any():
        return None
    best = near & (distance >= np.quantile(distance[near], 1 - GOAL_TOP_FRACTION))
    x, y = right[best].mean(), ahead[best].mean()
    if math.hypot(x, y) < 1e-9:
        return None
    return math.degrees(math.atan2(x, y))


_OPENING_TURN = re.compile(
    r"^\W*(?:turn|make|take)\b(?![^.,;]*\baround\b)[^.,;]*?\b(left|right)\b", re.IGNORECASE
)


def opening_side(instruction: str) -> str | None:
    """ "left" or "right" when the instruction's first clause is a turn to that side ("Turn
    to your left, ...", "Make a right. ..."), else None."""
    m = _OPENING_TURN.match(instruction)
    return m.group(1).lower() if m else None


def angle_deg(a: float, b: float) -> float:
    """The unsigned angle between two directions in degrees, 0..180."""
    return abs((a - b + 180.0) % 360.0 - 180.0)


def goal_direction_hits(
    pred_distance: np.ndarray, gt_distance: np.ndarray, m_per_px: float
) -> tuple[list[bool], int]:
    """Per state with a GT goal direction, whether the prediction is within WITHIN_DEG;
    and the number of states skipped because the GT map gives no direction.

    pred_distance (B or 1, S, S); a prediction without a direction counts as a miss.
    """
    hits, skipped = [], 0
    pred_distance = np.broadcast_to(pred_distance, gt_distance.shape)
    for pred, gt in zip(pred_distance, gt_distance, strict=True):
        want = goal_direction_deg(gt, m_per_px)
        if want is None:
            skipped += 1
            continue
        got = goal_direction_deg(pred, m_per_px)
        hits.append(got is not None and angle_deg(got, want) <= WITHIN_DEG)
    return hits, skipped


def straight_ahead_hits(gt_distance: np.ndarray, m_per_px: float) -> list[bool]:
    """The "goal straight ahead" baseline: per state with a GT direction, within WITHIN_DEG."""
    wants = [goal_direction_deg(gt, m_per_px) for gt in gt_distance]
    return [angle_deg(0.0, w) <= WITHIN_DEG for w in wants if w is not None]


def most_frequent_codes(tokens: torch.Tensor) -> torch.Tensor:
    """The most frequent code at each position over the rows (B, n) -> (1, n) (ties: lowest)."""
    return torch.stack([torch.bincount(column).argmax() for column in tokens.T])[None]


def nearest_code_cosine(codebook: torch.Tensor) -> torch.Tensor:
    """Each code's cosine similarity to its nearest other code: (K, D) -> (K,)."""
    unit = torch.nn.functional.normalize(codebook, dim=1)
    sim = unit @ unit.T
    sim.fill_diagonal_(float("-inf"))
    return sim.amax(dim=1)


def free_everywhere(constant: np.ndarray) -> np.ndarray:
    """`constant` (1, S, S, 3) with every pixel's occupancy set to observed free."""
    out = constant.copy()
    out[..., 0] = OBSERVED_FREE
    return out


def median_map(maps: np.ndarray) -> np.ndarray:
    """The per-pixel, per-channel median of maps (B, S, S, 3) -> (1, S, S, 3) uint8."""
    return np.round(np.median(maps, axis=0))[None].astype(np.uint8)
