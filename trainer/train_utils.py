"""Pieces every training job shares: DDP setup, LR schedule, resumable state, metrics, plots.

Training state is a directory of safetensors files (model, optimizer tensors, RNG states)
and one JSON file of scalars (no pickle anywhere), replaced atomically: a crash while saving
leaves the previous state intact.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file

STATE_JSON = "state.json"


def flag(default: Any, help: str) -> Any:
    """A config dataclass field with its --help text (see `add_config_arguments`)."""
    return field(default=default, metadata={"help": help})


def add_config_arguments(p: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """One --flag per field of a config dataclass made with `flag` (default None: unset)."""
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        name = "--" + f.name.replace("_", "-")
        if f.type == "bool":
            p.add_argument(name, action="store_true", default=None, help=f.metadata["help"])
        else:
            kind = {"int": int, "float": float}.get(f.type, str)
            p.add_argument(
                name, type=kind, default=None, help=f"{f.metadata['help']} (default {f.default})"
            )


def config_values(args: argparse.Namespace, cls: type, base: dict | None = None) -> dict:
    """Field values: `base` (e.g. a --smoke preset), then every flag that was given."""
    values = dict(base or {})
    for f in dataclasses.fields(cls):
        if getattr(args, f.name, None) is not None:
            values[f.name] = getattr(args, f.name)
    return values


@dataclass(frozen=True)
class Dist:
    """This process's place in the job (world 1 when not launched by torchrun)."""

    rank: int
    world: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str = "auto") -> Dist:
    """Join the process group from torchrun's env vars (gloo on CPU, nccl on GPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return Dist(rank, world, local_rank, dev)


def teardown_distributed() -> None:
    """Leave the process group, if any."""
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank (no-op alone)."""
    if dist.is_initialized():
        dist.barrier()


def all_gather_tensor(t: torch.Tensor) -> torch.Tensor:
    """Stack a same-shaped tensor from every rank: (world, *shape) (gloo needs CPU tensors)."""
    if not dist.is_initialized():
        return t[None].clone()
    out = [torch.empty_like(t) for _ in range(dist.get_world_size())]
    dist.all_gather(out, t.contiguous())
    return torch.stack(out)


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum of t over ranks (a copy)."""
    t = t.clone()
    if dist.is_initialized():
        dist.all_reduce(t)
    return t


def broadcast_module(module: torch.nn.Module) -> None:
    """Copy rank 0's parameters and buffers to every rank."""
    if dist.is_initialized():
        for t in list(module.parameters()) + list(module.buffers()):
            dist.broadcast(t.data, 0)


def cosine_lr(step: int, total: int, base: float, warmup: int, min_frac: float = 0.1) -> float:
    """Linear warm-up over `warmup` steps, then cosine decay to min_frac * base at `total`."""
    if step < warmup:
        return base * (step + 1) / warmup
    frac = min(1.0, (step - warmup) / max(1, total - warmup))
    return base * (min_frac + (1 - min_frac) * 0.5 * (1 + math.cos(math.pi * frac)))


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's state as flat named tensors plus a JSON-able dict of the rest."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, state in sd["state"].items():
        for key, value in state.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{idx}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars[f"{idx}.{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def load_optimizer_tensors(
    opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict
) -> None:
    """Inverse of `optimizer_tensors`."""
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    for name, value in meta["scalars"].items():
        idx, key = name.split(".", 1)
        state.setdefault(int(idx), {})[key] = value
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_state(directory: Path, files: dict[str, dict[str, torch.Tensor]], scalars: dict) -> None:
    """Write `{name}.safetensors` per entry of files plus state.json; atomic as a directory."""
    directory = Path(directory)
    tmp = directory.with_name(f".{directory.name}.tmp")
    old = directory.with_name(f".{directory.name}.old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name, tensors in files.items():
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tmp / name)
    (tmp / STATE_JSON).write_text(json.dumps({**scalars, "saved_at": time.time()}, indent=1))
    shutil.rmtree(old, ignore_errors=True)
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    shutil.rmtree(old, ignore_errors=True)


def load_state(directory: Path) -> tuple[dict[str, dict[str, torch.Tensor]], dict] | None:
    """The files and scalars of `save_state`, or None when there is no saved state."""
    directory = Path(directory)
    if not (directory / STATE_JSON).is_file():
        return None
    files = {p.name: load_file(p) for p in sorted(directory.glob("*.safetensors"))}
    return files, json.loads((directory / STATE_JSON).read_text())


class MetricsLog:
    """Append-only JSONL of training metrics (rank 0 writes)."""

    def __init__(self, path: Path, enabled: bool = True) -> None:
        self.path = Path(path)
        self.enabled = enabled

    def truncate_after(self, stage: str, step: int) -> None:
        """Drop records of `stage` past `step` (written by a run that was then interrupted)."""
        if not self.enabled or not self.path.is_file():
            return
        rows = [json.loads(line) for line in self.path.read_text().splitlines() if line]
        keep = [r for r in rows if r.get("stage") != stage or r.get("step", 0) <= step]
        self.path.write_text("".join(json.dumps(r) + "\n" for r in keep))

    def write(self, record: dict) -> None:
        """Append one record (with a wall-clock time)."""
        if self.enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("a") as f:
                f.write(json.dumps({**record, "time": round(time.time(), 3)}) + "\n")

    def read(self) -> list[dict]:
        """Every record so far."""
        if not self.path.is_file():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line]


def plot_losses(records: list[dict], out_dir: Path) -> list[Path]:
    """One loss-curve PNG per stage (records with a 'loss'), matplotlib Agg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    stages = dict.fromkeys(r["stage"] for r in records if "loss" in r)
    for stage in stages:
        rows = [r for r in records if r.get("stage") == stage and "loss" in r]
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1.2)
        ax.set(xlabel="step", ylabel="loss", title=f"SPT stage '{stage}'")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out_dir / f"{stage}_loss.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_curves(rows: list[dict], keys: tuple[str, ...], path: Path, title: str) -> Path:
    """One PNG with a curve per key present in `rows` (x: their 'step'), matplotlib Agg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in keys:
        points = [(r["step"], r[key]) for r in rows if r.get(key) is not None]
        if points:
            ax.plot(
                *zip(*points, strict=True),
                lw=1.2,
                label=key,
                marker="o" if len(points) < 20 else None,
            )
    ax.set(xlabel="step", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> None:
    """Refuse a --precision that is not one of `PRECISIONS` (ValueError naming them)."""
    if precision not in PRECISIONS:
        raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def autocast(precision: str, device: torch.device | str) -> contextlib.AbstractContextManager:
    """Mixed precision for a forward pass: bf16 is `torch.autocast(device's type, bfloat16)`
    (the weights, their gradients and the optimizer's state stay float32: autocast casts
    each op's inputs, never the parameters); fp32 is no change at all."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def checkpoint_limits():
    """The checkpoint loader's `CheckpointLimits`: the defaults, or the server's env vars
    where set (`MAPDREAM_MAX_CHECKPOINT_PARAMETERS`, `..._BYTES`: a `paper` janus checkpoint,
    4.04 B parameters and 16 GB in float32, needs both raised, as for the server).

    Raises:
        ValueError: a variable that is not an integer.
    """
    from mapdream.model.checkpoint import CheckpointLimits

    base, values = CheckpointLimits(), []
    for name, default in (("PARAMETERS", base.max_parameters), ("BYTES", base.max_bytes)):
        var = f"MAPDREAM_MAX_CHECKPOINT_{name}"
        try:
            values.append(int(os.environ.get(var, default)))
        except ValueError:
            raise ValueError(f"{var} must be an integer, got {os.environ[var]!r}") from None
    return CheckpointLimits(*values)


def peak_memory(device: torch.device) -> dict[str, float]:
    """{"cuda_peak_gib": the most memory torch has held on a CUDA `device` so far}, for a
    metrics record (how a GPU run's batch size is chosen); {} on any other device."""
    if device.type != "cuda":
        return {}
    return {"cuda_peak_gib": torch.cuda.max_memory_allocated(device) / 2**30}
