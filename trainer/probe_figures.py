"""The probe's figures: the report `mapdream-trainer probe` computes from its served states.

`analyse` runs the model again on the probed states (`probe_states.collect`) under each
input variant and each kind of map (`model_figures`) and turns that into the report's
figures: input sensitivity, the generated map's pixels, goal direction and tokens, first-
action agreement, the stop gate's, the opening turn's and the goal head's. The figures'
definitions on plain arrays are `probe_metrics`'s; this module feeds them the model.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import TYPE_CHECKING

import numpy as np
import torch

from mapdream.model.context import StepContext
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.sim.bev import BEVSpec
from mapdream.sim.episode import Action
from mapdream.sim.metrics import SUCCESS_DISTANCE_M
from mapdream_trainer.goal_head import GoalHead
from mapdream_trainer.probe_metrics import (
    WITHIN_DEG,
    angle_deg,
    donor_rows,
    free_everywhere,
    goal_direction_deg,
    goal_direction_hits,
    input_variants,
    median_map,
    most_frequent_codes,
    nearest_code_cosine,
    observed_patches,
    opening_side,
    pixel_metrics,
    pixel_sets,
    straight_ahead_hits,
)
from mapdream_trainer.probe_states import ProbeState, Served, first_action

if TYPE_CHECKING:
    from mapdream_trainer.probe import ProbeConfig


def _batches(n: int, size: int) -> list[slice]:
    return [slice(lo, min(n, lo + size)) for lo in range(0, n, size)]


@torch.inference_mode()
def model_figures(
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor | None,
    donors: np.ndarray,
    batch: int,
) -> dict[str, np.ndarray]:
    """Per state: the NLLs under each input variant, teacher-forced token hits, and the
    policy's first action given each kind of map (keys "policy_nll/as_served", ...)."""
    use_map = model.config.use_map
    expert = torch.tensor([model.actions.encode(s.expert_chunk) for s in states])
    per: dict[str, list[torch.Tensor]] = defaultdict(list)
    embed = model.bev_tokenizer.embed_codes
    if use_map:
        generated = torch.from_numpy(np.stack([s.tokens for s in served]))
        constant = most_frequent_codes(gt_tokens)
        grid = math.isqrt(model.config.bev.n_tokens)
    for rows in _batches(len(states), batch):
        ctx = StepContext.cat([s.ctx for s in served[rows]])
        donor_index = donors[rows]
        variants = input_variants(ctx, StepContext.cat([served[i].ctx for i in donor_index]))
        gt = gt_tokens[rows] if use_map else None
        codes = embed(gt) if use_map else None
        for name, v in variants.items():
            per[f"policy_nll/{name}"].append(-model.policy.logprobs(v, codes, expert[rows]).mean(1))
        if not use_map:
            continue
        logp = model.map_module.log_softmax(ctx, gt)  # (B, n, K), as served
        per["map_nll/as_served"].append(-logp.gather(-1, gt[..., None]).squeeze(-1).mean(1))
        per["teacher_forced_hits"].append((logp.argmax(-1) == gt).float().mean(1))
        for name, v in variants.items():
            if name != "as_served":
                per[f"map_nll/{name}"].append(-model.map_module.logprobs(v, gt).mean(1))
        # the map generated (greedy) from another episode's instruction, all else as served
        swapped = model.map_module.generate(variants["instruction"]).tokens
        per["instruction_swapped_tokens"].append(swapped)
        seen = observed_patches(np.stack([s.gt_bev for s in states[rows]]), grid)
        seen = torch.from_numpy(seen)
        maps = {
            "gt": gt,
            "shuffled": generated[donor_index],
            "constant": constant.expand_as(gt),
            "gt_observed": torch.where(seen, gt, generated[rows]),
            "gt_unobserved": torch.where(seen, generated[rows], gt),
        }
        if model.stop_gate is not None:  # the policy's own choice, before the gate's veto
            maps["ungated"] = generated[rows]
        for kind, tokens in maps.items():
            out = model.policy.generate(ctx, embed(tokens)).tokens.tolist()
            chosen = [first_action(model.actions.parse(t).actions) for t in out]
            per[f"first_action/{kind}"].append(torch.tensor(chosen))
    return {k: torch.cat(v).numpy() for k, v in per.items()}


def sensitivity(per: dict[str, np.ndarray], module: str) -> dict:
    """A module's mean NLL as served and its change under each input variant."""
    base = float(per[f"{module}_nll/as_served"].mean())
    names = [k.split("/")[1] for k in per if k.startswith(f"{module}_nll/")]
    delta = {n: float(per[f"{module}_nll/{n}"].mean()) - base for n in names if n != "as_served"}
    return {"nll": base, "delta": delta}


def map_figures(
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor,
    per: dict[str, np.ndarray],
    batch: int,
) -> dict:
    """Pixel-space quality, goal direction and token figures of the generated maps."""
    tok = model.bev_tokenizer
    gt = np.stack([s.gt_bev for s in states])
    sets = pixel_sets(gt, np.stack([s.view_bev for s in states]))
    generated = torch.from_numpy(np.stack([s.tokens for s in served]))
    frequent = most_frequent_codes(gt_tokens)
    preds = {
        "generated": np.stack([s.bev for s in served]),
        "instruction_swapped": np.concatenate(
            [
                tok.decode(torch.from_numpy(per["instruction_swapped_tokens"][r])).numpy()
                for r in _batches(len(gt), batch)
            ]
        ),
        "gt_tokens": np.concatenate(
            [tok.decode(gt_tokens[r]).numpy() for r in _batches(len(gt), batch)]
        ),
        "constant": median_map(gt),
        "most_frequent_code": tok.decode(frequent).numpy(),
        # observed pixels are mostly floor: "free everywhere" is the trivial map to beat there
        "free_everywhere": free_everywhere(median_map(gt)),
    }
    pixels = {k: {n: pixel_metrics(p, gt, w) for n, w in sets.items()} for k, p in preds.items()}
    m_per_px = BEVSpec(size_px=gt.shape[1]).m_per_px
    accuracy, skipped = {}, 0
    for kind, pred in preds.items():
        hits, skipped = goal_direction_hits(pred[..., 1], gt[..., 1], m_per_px)
        accuracy[kind] = float(np.mean(hits)) if hits else None
    ahead = straight_ahead_hits(gt[..., 1], m_per_px)
    accuracy["straight_ahead"] = float(np.mean(ahead)) if ahead else None
    tokens = {
        "teacher_forced_accuracy": float(per["teacher_forced_hits"].mean()),
        "free_running_accuracy": float((generated == gt_tokens).float().mean()),
        "most_frequent_code_accuracy": float((frequent == gt_tokens).float().mean()),
        "codes_in_use": int(torch.unique(gt_tokens).numel()),
        "codebook_size": tok.config.codebook_size,
        "median_nearest_code_cosine": float(nearest_code_cosine(tok.quantizer.codebook).median()),
    }
    goal = {"within_deg": 45.0, "states": len(gt) - skipped, "skipped": skipped}
    return {
        "pixels": pixels,
        "goal_direction": goal | {"accuracy": accuracy},
        "tokens": tokens,
        "instruction_effect": instruction_effect(pixels, accuracy),
    }


def instruction_effect(pixels: dict, goal_accuracy: dict) -> dict:
    """What another episode's instruction does to the generated map: the distance MAE's
    ratio (swapped / as served) on traversable observed and unobserved pixels, and the goal
    direction's accuracy change in points (swapped - as served)."""
    out: dict = {"distance_mae_ratio": {}}
    for name in ("observed", "unobserved"):
        a = pixels["generated"][name]["distance_mae"]
        b = pixels["instruction_swapped"][name]["distance_mae"]
        out["distance_mae_ratio"][name] = b / a if a and b is not None else None
    a, b = goal_accuracy["generated"], goal_accuracy["instruction_swapped"]
    out["goal_direction_points"] = 100 * (b - a) if a is not None and b is not None else None
    return out


@torch.inference_mode()
def goal_head_figures(
    model: MapDreamModel,
    head: GoalHead,
    states: list[ProbeState],
    served: list[Served],
    gt_tokens: torch.Tensor,
    donors: np.ndarray,
    batch: int,
) -> dict:
    """Figure 6: the goal head on the map module's BOS state (position 0 of `hidden`, which
    reads no map token), as served and with another episode's instruction."""
    degrees: dict[str, list[torch.Tensor]] = {"as_served": [], "instruction_swapped": []}
    for rows in _batches(len(states), batch):
        ctx = StepContext.cat([s.ctx for s in served[rows]])
        variants = input_variants(ctx, StepContext.cat([served[i].ctx for i in donors[rows]]))
        for name, v in (("as_served", ctx), ("instruction_swapped", variants["instruction"])):
            degrees[name].append(head.degrees(model.map_module.hidden(v, gt_tokens[rows])[:, 0]))
    m_per_px = BEVSpec(size_px=states[0].gt_bev.shape[0]).m_per_px
    wants = [goal_direction_deg(s.gt_bev[..., 1], m_per_px) for s in states]
    accuracy = {}
    for name, parts in degrees.items():
        got = torch.cat(parts).tolist()
        pairs = [(g, w) for g, w in zip(got, wants, strict=True) if w is not None]
        hits = [angle_deg(g, w) <= WITHIN_DEG for g, w in pairs]
        accuracy[name] = float(np.mean(hits)) if hits else None
    served_deg = torch.cat(degrees["as_served"]).tolist()
    sides = [
        (served_deg[i] < 0) == (side == "left")
        for i, s in enumerate(states)
        if s.t == 0 and (side := opening_side(s.instruction)) is not None
    ]
    a, b = accuracy["as_served"], accuracy["instruction_swapped"]
    return {
        "states": sum(w is not None for w in wants),
        "accuracy": accuracy,
        "instruction_swapped_points": 100 * (b - a) if a is not None and b is not None else None,
        "opening_turn_episodes": len(sides),
        "opening_turn_on_that_side": float(np.mean(sides)) if sides else None,
    }


def analyse(
    cfg: ProbeConfig,
    model: MapDreamModel,
    states: list[ProbeState],
    served: list[Served],
    head: GoalHead | None = None,
) -> dict:
    """The report (the JSON document) from the probed states (`head`: figure 6)."""
    use_map = model.config.use_map
    gt_tokens = None
    if use_map:
        maps = torch.from_numpy(np.stack([s.gt_bev for s in states]))
        gt_tokens = torch.cat(
            [model.bev_tokenizer.encode(maps[r]) for r in _batches(len(maps), cfg.batch)]
        )
    donors = donor_rows([s.episode_id for s in states], cfg.seed)
    per = model_figures(model, states, served, gt_tokens, donors, cfg.batch)
    expert_first = np.array([s.expert_chunk[0] for s in states])
    served_first = np.array([s.first_action for s in served])
    agree = {"generated": float(np.mean(served_first == expert_first))}
    report = {
        "split": cfg.split,
        "episodes": len({s.episode_id for s in states}),
        "every": cfg.every,
        "drive": cfg.drive,
        "driver": None if cfg.driver is None else str(cfg.driver),
        "states": len(states),
        "seed": cfg.seed,
        "use_map": use_map,
        "policy_map_codes": "gt" if use_map else None,
        "sensitivity": {
            "map": sensitivity(per, "map") if use_map else None,
            "policy": sensitivity(per, "policy"),
        },
        "pixels": None,
        "goal_direction": None,
        "tokens": None,
        "instruction_effect": None,
        "opening_turn": opening_turn(states, served),
        "first_action_agreement": agree,
        "goal_head": None,
        "skipped": [],
    }
    if model.stop_gate is not None:
        report["stop_gate"] = stop_gate_figures(model, states, served, per)
    if not use_map:
        agree["no_map"] = agree.pop("generated")
        report["skipped"].append(
            "map figures (map sensitivity, pixels, goal direction, tokens, first action by map "
            "kind): this checkpoint's policy reads no map (config.use_map False)"
        )
        return report
    kinds = ("gt", "shuffled", "constant", "gt_observed", "gt_unobserved")
    for kind in kinds + (("ungated",) if model.stop_gate is not None else ()):
        agree[kind] = float(np.mean(per[f"first_action/{kind}"] == expert_first))
    if head is not None:
        report["goal_head"] = goal_head_figures(
            model, head, states, served, gt_tokens, donors, cfg.batch
        )
    return report | map_figures(model, states, served, gt_tokens, per, cfg.batch)


def stop_gate_figures(
    model: MapDreamModel, states: list[ProbeState], served: list[Served], per: dict
) -> dict:
    """How well the stop gate tells states within the success distance of the goal: over all
    probed states, and over those where the policy itself (its generated map, no veto)
    would STOP first, the decisions the gate is for (`stop_gate.reach_scores`; None where
    the states are all near or all far)."""
    from mapdream_trainer.stop_gate import reach_scores

    reach = torch.tensor([s.goal_reach for s in served], dtype=torch.float64)
    near = torch.tensor([st.goal_distance_m <= SUCCESS_DISTANCE_M for st in states])
    own = per.get("first_action/ungated")
    if own is None:  # a no-map policy: its served action is its own up to the veto
        wants = torch.zeros(len(states), dtype=torch.bool)
    else:
        wants = torch.from_numpy(own == int(Action.STOP))
    threshold = model.config.stop_gate_threshold

    def scores(keep: torch.Tensor) -> dict | None:
        labels = near[keep]
        if not labels.any() or labels.all():
            return None
        return reach_scores(reach[keep], labels, threshold)

    return {
        "threshold": threshold,
        "states": len(states),
        "near": int(near.sum()),
        "all": scores(torch.ones_like(near)),
        "policy_stops": int(wants.sum()),
        "policy_stops_near": int((wants & near).sum()),
        "at_policy_stops": scores(wants),
    }


def goal_on_side(sv: Served, left: bool, m_per_px: float) -> bool | None:
    """Whether the served map's goal direction lies on that side (None: no map, or no
    direction in it)."""
    deg = goal_direction_deg(sv.bev[..., 1], m_per_px) if sv.bev is not None else None
    return None if deg is None else (deg < 0) == left


def opening_turn(states: list[ProbeState], served: list[Served]) -> dict:
    """The plainest instruction following: at the first state of episodes whose instruction
    opens with a left or right turn ("Turn left, ...", "Make a right. ..."), the share where
    the policy's first action turns that way, and where the generated map's goal direction
    (the probe's definition) lies on that side; with how often the expert turns that way."""
    m_per_px = BEVSpec().m_per_px
    rows = []
    for s, sv in zip(states, served, strict=True):
        side = opening_side(s.instruction)
        if s.t != 0 or side is None:
            continue
        turn = int(Action.TURN_LEFT if side == "left" else Action.TURN_RIGHT)
        on_side = goal_on_side(sv, side == "left", m_per_px)
        rows.append((sv.first_action == turn, on_side, s.expert_chunk[0] == turn))
    maps = [r[1] for r in rows if r[1] is not None]
    return {
        "episodes": len(rows),
        "policy_turns_that_way": float(np.mean([r[0] for r in rows])) if rows else None,
        "map_goal_on_that_side": float(np.mean(maps)) if maps else None,
        "expert_turns_that_way": float(np.mean([r[2] for r in rows])) if rows else None,
    }
