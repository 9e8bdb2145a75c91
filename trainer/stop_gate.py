"""`mapdream-trainer stop-gate`: train a stop gate for a checkpoint and write the gated model.

Why: most failed episodes of a policy taught on GT maps end in a STOP far from the goal,
where the generated map wrongly draws the goal beside the agent (docs/training.md, "A stop
gate"). The gate (`mapdream.model.stop_gate`) learns, from the collected states with their
geodesic distance to the goal, whether the goal is within `radius_m`, reading no map: the
instruction, the history with its poses and the current frame. Those states include the
learned agents' own DAgger rounds, so it sees the places where they stopped wrongly. Its
reader starts from a no-map policy (`--reader`), which already reads those inputs to act.
The frame encoder is the checkpoint's, frozen (its trunk features are cached as in `spt`).
Validation: the states of held-out houses (`val_houses` of 10), reported as AUC and as the
shares of far states vetoed and near states let through at the threshold.

`--target room` trains a room gate instead: at every state, the room type the agent stands
in and the room type of the goal (both the simulator's, cached per run like the distances),
each by cross-entropy; its reach is the chance that they match. Its validation adds both
accuracies. `--target room-near` adds a third head, trained only on the states in a room of
the goal's type: is the goal within `radius_m` there? The reach is the room match times it.
`--init-gate C` starts the gate from C's (reader and room heads; a new near head starts from
nothing), and its validation reports C's gate on the same held-out states beside the new one.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from mapdream.model.mapdream_model import MapDreamModel
from mapdream.model.stop_gate import StopGate
from mapdream.sim.scene import ROOM_TYPES
from mapdream_trainer import train_utils as tu
from mapdream_trainer.sample_table import (
    Part,
    SampleTable,
    TrunkFeatures,
    hash_seed,
    load_or_compute_parts,
)

_f = tu.flag
GOAL_DISTANCE = "goal_distance"  # a file per collected directory (`sample_table.Part`)
ROOM_LABELS = "room_labels"  # the same, (N, 2): the room type here and the goal's
TARGETS = ("reach", "room", "room-near")
STATE = "state"
_RUN_CONTROL = ("resume", "threads", "log_every", "checkpoint_every")  # a resume may change them


@dataclass(frozen=True)
class StopGateConfig:
    """Settings of one stop-gate job (each field is a --flag)."""

    checkpoint: str = _f(
        "mapdream/checkpoints/default", "the model to gate (its frame encoder reads)"
    )
    reader: str = _f(
        "", "checkpoint whose policy starts the gate's reader, best a no-map one (default: "
        "--checkpoint's own policy, read without its map)",
    )  # fmt: skip
    gate_from: str = _f(
        "", "a gated checkpoint whose gate to give --checkpoint as it is, without training"
        " (the two must share their frame encoder, which the gate reads): e.g. to gate a"
        " no-map twin with the shipped model's gate",
    )  # fmt: skip
    data: str = _f("data/samples", "collected samples; several: a,b (DAgger rounds help most)")
    features_from: str = _f("", "a run directory to read cached trunk features from (an spt --out)")
    out: str = _f("runs/stop-gate", "output: state/, metrics.jsonl, summary.json, checkpoint/")
    steps: int = _f(1500, "optimizer steps")
    batch_size: int = _f(32, "states per step")
    lr: float = _f(1e-4, "peak LR (cosine decay after a linear warm-up)")
    warmup_steps: int = _f(50, "linear LR warm-up steps")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    target: str = _f(
        "reach", "reach: one logit, the goal within --radius-m; room: the room type here and"
        " the goal's, the reach their chance to match; room-near: room, times a head's chance"
        " that the goal is within --radius-m given a room of the goal's type",
    )  # fmt: skip
    init_gate: str = _f(
        "", "a gated checkpoint whose gate starts this one's reader and heads (a room gate's"
        " for --target room-near: its near head starts from nothing); same frame encoder",
    )  # fmt: skip
    radius_m: float = _f(3.0, "the goal counts as within reach this near (R2R-CE's success radius)")
    threshold: float = _f(0.5, "the gated model vetoes STOP below this reach probability")
    stop_share: float = _f(
        0.0, "share of each batch drawn from the last states of the rollouts a learned policy"
        " drove (`collect --dagger-policy model`) and ended by its STOP: its wrong STOPs are the"
        " states a gate must veto, rare among the rest",
    )  # fmt: skip
    val_houses: int = _f(1, "houses in 10 held out for validation (by a hash of the house id)")
    val_states: int = _f(3000, "held-out states the validation scores")
    seed: int = _f(0, "seed of the head, the batches and the held-out draw")
    checkpoint_every: int = _f(250, "save the training state every N steps")
    log_every: int = _f(25, "write a metrics record every N steps")
    resume: bool = _f(False, "continue from --out/state (else --out must hold no state)")
    threads: int = _f(0, "torch intra-op threads (0: leave torch's default)")

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.radius_m <= 0:
            raise ValueError("--steps, --batch-size must be >= 1, --lr and --radius-m > 0")
        if not 0 <= self.threshold <= 1:
            raise ValueError(f"--threshold must be in [0, 1], got {self.threshold}")
        if not 0 <= self.stop_share <= 1:
            raise ValueError(f"--stop-share must be in [0, 1], got {self.stop_share}")
        if not 0 <= self.val_houses < 10:
            raise ValueError(f"--val-houses must be in 0..9, got {self.val_houses}")
        if self.target not in TARGETS:
            raise ValueError(f"--target must be one of {', '.join(TARGETS)}, got {self.target!r}")
        if self.init_gate and (self.gate_from or self.reader):
            raise ValueError("--init-gate starts the reader itself: drop --gate-from / --reader")


def goal_distances(table: SampleTable, dirs: list[str], progress: bool = True) -> torch.Tensor:
    """Every sample's geodesic distance (m) to its episode's goal, (N,) float32, each collected
    directory's computed once from its episodes file and cached (`load_or_compute_parts`)."""
    from mapdream.sim.house import load_scene
    from mapdream.sim.navgrid import NavGrid

    grid = functools.lru_cache(maxsize=1)(lambda scene_id: NavGrid.from_scene(load_scene(scene_id)))

    def per_episode(episode):
        gx, _, gz = episode.goal_position
        return grid(episode.scene_id).geodesic_field(gx, gz).at

    return _state_labels(GOAL_DISTANCE, table, dirs, per_episode, torch.float32, progress)


def room_labels(table: SampleTable, dirs: list[str], progress: bool = True) -> torch.Tensor:
    """Every sample's room type index (`ROOM_TYPES`) where the agent stands and where its
    episode's goal lies, (N, 2) int64 (a doorway belongs to the nearest room), cached like
    `goal_distances`."""
    from mapdream.sim.house import load_scene

    scene_of = functools.lru_cache(maxsize=1)(load_scene)

    def per_episode(episode):
        scene, (gx, _, gz) = scene_of(episode.scene_id), episode.goal_position
        goal = ROOM_TYPES.index(scene.nearest_room(gx, gz).room_type)
        return lambda x, z: (ROOM_TYPES.index(scene.nearest_room(x, z).room_type), goal)

    labels = _state_labels(ROOM_LABELS, table, dirs, per_episode, torch.long, progress)
    return labels.reshape(-1, 2)


def _state_labels(name, table: SampleTable, dirs, per_episode, dtype, progress) -> torch.Tensor:
    """`per_episode(episode)(x, z)` at every sample's pose, concatenated over the collected
    directories, each computed once from its episodes file and cached under `name`."""
    from mapdream.sim.r2r_format import read_episodes

    parts = table.parts()
    where = dict(zip((p.fingerprint for p in parts), table.index.directories, strict=True))

    def compute(part: Part) -> torch.Tensor:
        directory = Path(where[part.fingerprint])
        split = json.loads((directory / "manifest.json").read_text())["config"]["split"]
        episodes = read_episodes(directory / "episodes" / f"{split}.json.gz")[0]
        by_id = {e.episode_id: e for e in episodes}
        out, label, episode_id = [], None, None
        for i in tqdm(part.rows, desc=f"{name} {directory}", disable=not progress):
            episode = by_id[table.metas[int(table.rollout[i])]["episode_id"]]
            if episode.episode_id != episode_id:
                label, episode_id = per_episode(episode), episode.episode_id
            x, z, _ = table.poses[i]
            out.append(label(float(x), float(z)))
        return torch.tensor(out, dtype=dtype)

    return load_or_compute_parts(name, nn.Module(), parts, dirs, compute)


def held_out(table: SampleTable, val_houses: int) -> torch.Tensor:
    """Which rows belong to the held-out houses (a stable hash of the house id), (N,) bool."""
    house = [m["scene_id"] for m in table.metas]
    held = torch.tensor([_house_hash(h) % 10 < val_houses for h in house], dtype=torch.bool)
    return held[table.rollout[: table.n_real]]


def _house_hash(house: str) -> int:
    return int.from_bytes(hashlib.sha256(house.encode()).digest()[:8], "little")


def policy_stops(table: SampleTable) -> torch.Tensor:
    """Rows where a learned policy stopped: the last state of each rollout that a model drove
    (its directory collected with `--dagger-policy model`) and that ended by STOP."""
    rows, first = [], 0
    for manifest in table.index.manifests:
        n = sum(s["rollouts"] for s in manifest["shards"])
        if manifest["config"].get("dagger_policy") == "model":
            for r in range(first, first + n):
                meta = table.metas[r]
                if meta["kind"] == "dagger" and meta.get("ended") == "stop":
                    rows.append(int(table.rollout_first[r]) + meta["n_states"] - 1)
        first += n
    return torch.tensor(rows, dtype=torch.long)


def reach_scores(reach: torch.Tensor, near: torch.Tensor, threshold: float) -> dict[str, float]:
    """How well reach probabilities (N,) tell near states (N,) bool: the AUC (ties count half),
    the shares of far states vetoed and of near states let through at `threshold`."""
    if near.all() or not near.any():
        raise ValueError("scoring the gate needs both near and far states")
    ranks = torch.from_numpy(_average_ranks(reach.double().numpy()))
    n_near = int(near.sum())
    auc = (ranks[near].sum() - n_near * (n_near + 1) / 2) / (n_near * (len(near) - n_near))
    allowed = reach >= threshold
    return {
        "auc": float(auc),
        "far_vetoed": float((~allowed[~near]).double().mean()),
        "near_allowed": float(allowed[near].double().mean()),
        "near_share": float(near.double().mean()),
    }


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of x, ties given their mean rank."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(len(x))
    ranks[order] = np.arange(1, len(x) + 1)
    values, inverse = np.unique(x, return_inverse=True)
    sums = np.bincount(inverse, weights=ranks, minlength=len(values))
    return (sums / np.bincount(inverse, minlength=len(values)))[inverse]


def build_gate(
    model: MapDreamModel,
    reader: MapDreamModel,
    seed: int,
    room_types: int = 0,
    near: bool = False,
) -> StopGate:
    """A gate for `model` whose reader starts as `reader`'s policy, a room gate of
    `room_types` types if > 0, with a near head if `near` (raises ValueError if the two
    policies differ in shape)."""
    torch.manual_seed(seed)
    cfg = dataclasses.replace(model.config, stop_gate_room_types=room_types, stop_gate_near=near)
    gate = StopGate(cfg, model.config.map_module.d_model)
    try:
        gate.reader.load_state_dict(reader.policy.state_dict())
    except RuntimeError as err:
        first = str(err).splitlines()[0]
        raise ValueError(f"--reader: its policy is not shaped like the model's: {first}") from None
    return gate


def init_from_gate(gate: StopGate, model: MapDreamModel, checkpoint: str) -> MapDreamModel:
    """Load `checkpoint`'s gate into `gate` (all of it but a near head it lacks); the donor
    model (raises ValueError without a gate, on another frame encoder or head shapes)."""
    donor = _gate_donor(model, checkpoint, "--init-gate")
    theirs = donor.stop_gate.state_dict()
    mine = gate.state_dict()
    fresh = {k for k in mine if k.startswith("near_head.")}
    if set(theirs) - set(mine) or set(mine) - fresh - set(theirs):
        raise ValueError(f"--init-gate: {checkpoint}'s gate has other heads than this one")
    if any(theirs[k].shape != mine[k].shape for k in theirs):
        raise ValueError(f"--init-gate: {checkpoint}'s gate is shaped unlike --target's")
    gate.load_state_dict(theirs, strict=False)
    return donor


def _gate_donor(model: MapDreamModel, checkpoint: str, flag: str) -> MapDreamModel:
    """The gated model at `checkpoint`, checked to read `model`'s frame encoder."""
    donor = MapDreamModel.load(checkpoint)
    if donor.stop_gate is None:
        raise ValueError(f"{flag}: {checkpoint} has no stop gate")
    mine, theirs = model.frame_encoder.state_dict(), donor.frame_encoder.state_dict()
    if mine.keys() != theirs.keys() or not all(torch.equal(mine[k], theirs[k]) for k in mine):
        raise ValueError(
            f"{flag}: {checkpoint}'s frame encoder is not --checkpoint's, and its gate"
            " reads that encoder's features"
        )
    return donor


def predict(
    gate: StopGate, model: MapDreamModel, table, features, rows: torch.Tensor
) -> torch.Tensor:
    """The gate's reach probabilities of `rows`, (len(rows),)."""
    return torch.sigmoid(torch.cat(_over_rows(gate, model, table, features, rows, gate)))


def room_heads(
    gate: StopGate, model: MapDreamModel, table, features, rows: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """A room gate's `StopGate.heads` at `rows`, in one pass of its reader."""
    parts = _over_rows(gate, model, table, features, rows, gate.heads)
    here, goal, near = zip(*parts, strict=True)
    return torch.cat(here), torch.cat(goal), None if near[0] is None else torch.cat(near)


@torch.no_grad()
def _over_rows(gate: StopGate, model, table, features, rows: torch.Tensor, read) -> list:
    """`read(ctx)` of each chunk of `rows`, the gate in eval mode."""
    was = gate.training
    gate.eval()
    out = [read(features.context(model, table, c, "cpu")) for c in rows.split(256)]
    gate.train(was)
    return out


def validate(
    gate: StopGate,
    model: MapDreamModel,
    table,
    features,
    near,
    rows,
    cfg: StopGateConfig,
    rooms: torch.Tensor | None = None,
) -> dict:
    """Scores on up to `val_states` of the held-out `rows`, all of them ("val") and their
    DAgger states ("val_dagger"); a set that is all near or all far is left out. A room gate
    (`rooms`: its labels) adds the accuracy of both room types ("room_accuracy"), a near
    head its scores on the states in a room of the goal's type ("val_near_in_room")."""
    if len(rows) == 0:
        return {}
    pick = torch.randperm(len(rows), generator=torch.Generator().manual_seed(cfg.seed))
    rows = rows[pick[: cfg.val_states]]
    if rooms is None:
        reach = predict(gate, model, table, features, rows)
    else:
        here, goal, near_logit = room_heads(gate, model, table, features, rows)
        reach = StopGate.reach(here, goal, near_logit)
    dagger = torch.tensor([table.kinds[int(table.rollout[i])] == "dagger" for i in rows])
    out = {}
    for name, keep in (("val", torch.ones_like(dagger)), ("val_dagger", dagger)):
        labels = near[rows][keep]
        if labels.any() and not labels.all():
            out[name] = reach_scores(reach[keep], labels, cfg.threshold) | {
                "states": int(keep.sum())
            }
    if rooms is not None:
        out["room_accuracy"] = room_accuracy(here, goal, rooms[rows])
        same = rooms[rows, 0] == rooms[rows, 1]
        labels = near[rows][same]
        if near_logit is not None and labels.any() and not labels.all():
            scores = torch.sigmoid(near_logit[same])  # P(within reach | the goal's room type)
            out["val_near_in_room"] = reach_scores(scores, labels, cfg.threshold) | {
                "states": int(same.sum())
            }
    return out


def room_accuracy(here: torch.Tensor, goal: torch.Tensor, labels: torch.Tensor) -> dict[str, float]:
    """How often a room gate's most likely room types (`here`, `goal`: its logits, (N, K))
    are right against `labels` (N, 2): where the agent stands ("here"), where the goal lies
    ("goal"), and whether the two match ("match", the room match at 0.5 against the labels')."""
    same = labels[:, 0] == labels[:, 1]
    return {
        "here": float((here.argmax(-1) == labels[:, 0]).double().mean()),
        "goal": float((goal.argmax(-1) == labels[:, 1]).double().mean()),
        "match": float(((StopGate.match(here, goal) >= 0.5) == same).double().mean()),
        "match_share": float(same.double().mean()),
    }


def run(cfg: StopGateConfig, progress: bool = True) -> dict:
    """Train the gate, score it on held-out houses, write OUT/checkpoint; the summary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    state = tu.load_state(out / STATE)
    if state is not None and not cfg.resume:
        raise ValueError(f"{out / STATE} holds a run: pass --resume, or choose another --out")
    settings = {k: v for k, v in asdict(cfg).items() if k not in _RUN_CONTROL}
    # a field added since the run was saved reads as its default
    saved = asdict(StopGateConfig()) | (state[1]["config"] if state is not None else {})
    if state is not None and {k: saved.get(k) for k in settings} != settings:
        differ = sorted(k for k, v in settings.items() if saved.get(k) != v)
        raise ValueError(f"--resume with other settings than the saved run's: {differ}")
    model = MapDreamModel.load(cfg.checkpoint)
    replaced = model.stop_gate is not None
    model.remove_stop_gate()  # a gated checkpoint gets the new gate instead of its own
    if cfg.gate_from:
        return _transplant(model, replaced, cfg)
    model.requires_grad_(False)
    reader = MapDreamModel.load(cfg.reader) if cfg.reader else model
    by_room = cfg.target in ("room", "room-near")
    room_types = len(ROOM_TYPES) if by_room else 0
    gate = build_gate(model, reader, cfg.seed, room_types, cfg.target == "room-near")
    init = None
    if cfg.init_gate:
        init = init_from_gate(gate, model, cfg.init_gate).stop_gate.eval()
    table = SampleTable(cfg.data, model.config.history_frames, progress=progress)
    dirs = [str(out), cfg.features_from or None]
    features = TrunkFeatures.load_or_compute(model.frame_encoder, table, dirs, "cpu")
    near = goal_distances(table, [str(out)], progress) <= cfg.radius_m
    rooms = room_labels(table, [str(out)], progress) if by_room else None
    held = held_out(table, cfg.val_houses)
    train_rows = torch.nonzero(~held).squeeze(1)
    if len(train_rows) == 0:
        raise ValueError("no training states: every house is held out")
    stops = policy_stops(table)
    stops = stops[~held[stops]]
    if cfg.stop_share > 0 and len(stops) == 0:
        raise ValueError("--stop-share: no learned policy's STOP among the training states")
    opt = torch.optim.AdamW(gate.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step = 0
    if state is not None:
        files, scalars = state
        gate.load_state_dict(files["gate.safetensors"])
        tu.load_optimizer_tensors(opt, files["optimizer.safetensors"], scalars["optimizer"])
        step = scalars["step"]
    metrics = tu.MetricsLog(out / "metrics.jsonl")
    metrics.truncate_after("stop_gate", step)
    gate.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="stop gate", disable=not progress)
    losses = []
    while step < cfg.steps:
        g = torch.Generator().manual_seed(hash_seed(cfg.seed, step))
        idx = train_rows[torch.randint(len(train_rows), (cfg.batch_size,), generator=g)]
        if cfg.stop_share > 0:
            pick = stops[torch.randint(len(stops), (cfg.batch_size,), generator=g)]
            idx = torch.where(torch.rand(cfg.batch_size, generator=g) < cfg.stop_share, pick, idx)
        lr = tu.cosine_lr(step, cfg.steps, cfg.lr, min(cfg.warmup_steps, max(1, cfg.steps // 5)))
        for group in opt.param_groups:
            group["lr"] = lr
        ctx = features.context(model, table, idx, "cpu")
        if rooms is None:
            loss = F.binary_cross_entropy_with_logits(gate(ctx), near[idx].float())
        else:
            here, goal, near_logit = gate.heads(ctx)
            loss = F.cross_entropy(here, rooms[idx, 0]) + F.cross_entropy(goal, rooms[idx, 1])
            same = rooms[idx, 0] == rooms[idx, 1]
            if near_logit is not None and same.any():  # P(near | the goal's room type)
                target = near[idx][same].float()
                loss = loss + F.binary_cross_entropy_with_logits(near_logit[same], target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(gate.parameters(), 1.0)
        opt.step()
        step += 1
        losses.append(loss.item())
        bar.update(1)
        if step % cfg.log_every == 0 or step == cfg.steps:
            metrics.write(
                {"stage": "stop_gate", "step": step, "loss": float(np.mean(losses)), "lr": lr}
            )
            bar.set_postfix(loss=f"{np.mean(losses):.4f}")
            losses = []
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            opt_tensors, opt_meta = tu.optimizer_tensors(opt)
            files = {"gate.safetensors": gate.state_dict(), "optimizer.safetensors": opt_tensors}
            tu.save_state(
                out / STATE, files, {"step": step, "config": asdict(cfg), "optimizer": opt_meta}
            )
    bar.close()
    summary: dict = {"config": asdict(cfg), "train_states": len(train_rows)}
    summary["train_policy_stops"] = len(stops)
    summary["replaced_gate"] = replaced
    held_rows = torch.nonzero(held).squeeze(1)
    summary |= validate(gate, model, table, features, near, held_rows, cfg, rooms)
    if init is not None:  # the starting gate on the same states, to compare
        summary["init_gate"] = validate(init, model, table, features, near, held_rows, cfg, rooms)
    tu.plot_losses(metrics.read(), out / "plots")
    model.add_stop_gate(gate.eval(), cfg.threshold)
    suffix = {"reach": "stop-gate", "room": "room-gate", "room-near": "room-near-gate"}[cfg.target]
    model.save(out / "checkpoint", _gated_version(model, replaced, suffix), " ".join(sys.argv))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _gated_version(model: MapDreamModel, replaced: bool, suffix: str) -> str:
    """The gated checkpoint's version: the model's, its old gate's suffix dropped, + suffix."""
    base = model.version.rsplit("+", 1)[0] if replaced else model.version
    return f"{base}+{suffix}"


def _transplant(model: MapDreamModel, replaced: bool, cfg: StopGateConfig) -> dict:
    """Give `model` the gate of `cfg.gate_from` (its threshold unless --threshold says
    otherwise), write OUT/checkpoint; the summary."""
    donor = _gate_donor(model, cfg.gate_from, "--gate-from")
    near = donor.stop_gate.near_head is not None
    gate = build_gate(model, model, cfg.seed, donor.stop_gate.room_types, near)
    gate.load_state_dict(donor.stop_gate.state_dict())
    model.add_stop_gate(gate.eval(), cfg.threshold)
    suffix = donor.version.rsplit("+", 1)[-1] if "+" in donor.version else "stop-gate"
    version = _gated_version(model, replaced, suffix)
    model.save(Path(cfg.out) / "checkpoint", version, " ".join(sys.argv))
    # nothing trains here: the summary names only what a transplant reads
    used = {k: getattr(cfg, k) for k in ("checkpoint", "gate_from", "out", "threshold")}
    summary = {"config": used, "gate_from": cfg.gate_from, "replaced_gate": replaced,
               "model_version": version}  # fmt: skip
    (Path(cfg.out) / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `stop-gate` flags (one per StopGateConfig field)."""
    tu.add_config_arguments(p, StopGateConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer stop-gate`."""
    try:
        cfg = StopGateConfig(**tu.config_values(args, StopGateConfig))
        summary = run(cfg, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
    names = ("val", "val_dagger", "room_accuracy", "val_near_in_room")
    for prefix, scores in (("", summary), ("init_gate ", summary.get("init_gate", {}))):
        for name in names:
            if name in scores:
                print(
                    prefix + name,
                    " ".join(
                        f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                        for k, v in scores[name].items()
                    ),
                )
    print(f"wrote {Path(cfg.out) / 'checkpoint'} and {Path(cfg.out) / 'summary.json'}")
    return 0
