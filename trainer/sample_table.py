"""Every collected sample's small fields in memory, and batches drawn at random across them.

Why: the streaming shuffle put about 7 houses in a batch of 32 (issue 17); once the frame
encoder's trunk is frozen and its features cached (`TrunkFeatures`), a sample is a handful
of indices, so every batch can be drawn uniformly from all samples of all houses. Batches
come from a per-step seed, so a resumed run draws what an uninterrupted one would.
"""

from __future__ import annotations

import hashlib
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from tqdm import tqdm

from mapdream.data.samples import SampleShards
from mapdream.model.context import StepContext
from mapdream.model.frame_encoder import FrameEncoder, resize_frames
from mapdream.model.mapdream_model import MapDreamModel
from mapdream.pipeline import history_slots, pack_history, pack_poses


class SampleTable:
    """Per sample: rollout, state index, pose, expert labels; per rollout: instruction, kind.

    Sample i is the i-th of `SampleShards` order, so `rollout_first[r] + t` is its row.
    """

    def __init__(self, data: str, history_frames: int, progress: bool = True) -> None:
        self.index = SampleShards(data, history_frames)
        self.history_frames = history_frames
        self.rollout_first = torch.from_numpy(self.index.rollout_rows())
        metas, poses, labels = [], [], []
        for k in range(len(self.index.shards)):
            shard = self.index.shard(k)
            metas += shard.rollouts
            poses.append(shard._t["poses"])
            labels.append(shard._t["labels"])
        self.metas = metas
        self.instructions = [m["instruction"] for m in metas]
        self.kinds = [m["kind"] for m in metas]
        n_states = torch.tensor([m["n_states"] for m in metas])
        self.rollout = torch.repeat_interleave(torch.arange(len(metas)), n_states)
        self.t = torch.arange(len(self.rollout)) - self.rollout_first[self.rollout]
        self.poses = [tuple(map(float, p)) for p in np.concatenate(poses)]
        self.labels = torch.from_numpy(np.concatenate(labels).astype(np.int64))
        self.progress = progress
        self._bev: torch.Tensor | None = None

    def instruction(self, i: int) -> str:
        """Sample i's instruction."""
        return self.instructions[int(self.rollout[i])]

    def __len__(self) -> int:
        return len(self.rollout)

    def draw(
        self, batch_size: int, seed: int, stage: int, step: int, rank: int, start: float = 0.0
    ) -> torch.Tensor:
        """Sample indices of one batch, uniform over all collected samples (a seed per step),
        each replaced by its rollout's first state with probability `start` (where no
        history says which way the goal lies: only the instruction does)."""
        g = torch.Generator().manual_seed(hash_seed(seed, stage, step, rank))
        idx = torch.randint(len(self), (batch_size,), generator=g)
        if start > 0:
            first = self.rollout_first[self.rollout[idx]]
            idx = torch.where(torch.rand(batch_size, generator=g) < start, first, idx)
        return idx

    def bev(self) -> torch.Tensor:
        """Every sample's GT BEV map, (N, S, S, 3) uint8, decoded once."""
        if self._bev is None:
            self._bev = self.bev_rows(range(len(self)))
        return self._bev

    def bev_rows(self, rows: range) -> torch.Tensor:
        """The GT BEV maps of samples `rows`, (len(rows), S, S, 3) uint8 (decoded now, unless
        every map is decoded already)."""
        if self._bev is not None:
            return self._bev[rows.start : rows.stop]
        first = self.index.bev(0, 0)
        out = torch.empty((len(rows), *first.shape), dtype=torch.uint8)
        bar = tqdm(rows, desc="GT maps", disable=not self.progress, file=sys.stderr)
        for k, i in enumerate(bar):
            out[k] = torch.from_numpy(self.index.bev(int(self.rollout[i]), int(self.t[i])))
        return out

    def parts(self) -> list[Part]:
        """The rows of each collected directory, what caches of them are keyed by."""
        out, row, shard = [], 0, 0
        for d, m in zip(self.index.directories, self.index.manifests, strict=True):
            shards = range(shard, shard + len(m["shards"]))
            n = int(self.index.sample_counts[shards.start : shards.stop].sum())
            out.append(Part(SampleShards(d).fingerprint(), range(row, row + n), shards))
            row, shard = row + n, shards.stop
        return out

    @property
    def has_views(self) -> bool:
        """Whether the samples hold the frame encoder's view targets (samples format 2)."""
        return self.index.has_views

    def views(self, idx: torch.Tensor) -> np.ndarray:
        """The view targets of samples `idx`, (B, S, S, 3) uint8 (`ViewTargets`)."""
        return np.stack([self.index.view(int(self.rollout[i]), int(self.t[i])) for i in idx])

    def frames(self, idx: torch.Tensor) -> np.ndarray:
        """The RGB frames of samples `idx`, (B, S, S, 3) uint8."""
        return np.stack([self.index.frame(int(self.rollout[i]), int(self.t[i])) for i in idx])

    def history_rows(self, i: int) -> list[int]:
        """Rows of the frames O_t shows for sample i (`pipeline.history_slots`)."""
        first, t = int(self.rollout_first[self.rollout[i]]), int(self.t[i])
        return [first + j for j in history_slots(t, self.history_frames)]

    def past_poses(self, i: int) -> list[tuple[float, float, float]]:
        """Poses of every frame before sample i in its rollout."""
        first = int(self.rollout_first[self.rollout[i]])
        return self.poses[first : first + int(self.t[i])]


@dataclass(frozen=True)
class Part:
    """One collected directory's share of the rows: caches are kept per part, so a run that
    adds a directory (a DAgger round) computes only that directory's rows."""

    fingerprint: str  # of its manifest (`SampleShards.fingerprint`)
    rows: range
    shards: range  # its shards in `SampleShards` order


def load_or_compute_parts(
    name: str,
    module: torch.nn.Module,
    parts: list[Part],
    dirs: list[str | None],
    compute: Callable[[Part], torch.Tensor],
    write: bool = True,
) -> torch.Tensor:
    """What `module` makes of every part's rows, concatenated: each part read from
    `<dir>/<name>/` of the first of `dirs` that holds it for this module, else computed and
    written to the first of `dirs` (`write`)."""
    out = []
    for part in parts:
        key = cache_key(module, part.fingerprint)
        file = Path(name) / f"{key[:24]}.safetensors"
        tensor = None
        for where in filter(None, dirs):
            tensor = load_keyed(Path(where) / file, key, "data")
            if tensor is not None:
                break
        if tensor is None:
            tensor = compute(part)
            if write:
                path = Path(dirs[0]) / file
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")  # DDP ranks write alike
                save_file({"data": tensor.contiguous()}, tmp, metadata={"key": key})
                os.replace(tmp, path)
        out.append(tensor)
    return torch.cat(out)


def hash_seed(*parts: int) -> int:
    """A 63-bit seed from integers (stable across runs and machines)."""
    digest = hashlib.sha256(",".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


class TrunkFeatures:
    """The frozen frame encoder trunk's feature map of every collected frame, (N, C, g, g)
    fp16, cached on disk under a digest of the trunk's weights and the samples."""

    DIR = "trunk_features"  # a file per collected directory (`Part`)

    def __init__(self, features: torch.Tensor) -> None:
        self.features = features

    @classmethod
    def load_or_compute(
        cls, encoder: FrameEncoder, table: SampleTable, dirs: list[str], device: torch.device
    ) -> TrunkFeatures:
        """Each collected directory's features from the first of `dirs` that holds them for
        this trunk, else computed (and written to the first)."""
        return cls(
            load_or_compute_parts(
                cls.DIR,
                encoder.stages,
                table.parts(),
                dirs,
                lambda part: cls.compute(encoder, table, device, part.shards).features,
            )
        )

    @classmethod
    @torch.inference_mode()
    def compute(
        cls,
        encoder: FrameEncoder,
        table: SampleTable,
        device: torch.device,
        shards: range | None = None,
    ) -> TrunkFeatures:
        """Every frame of `shards` (all by default) through the trunk once, shard by shard,
        in batches of 256."""
        index, size = table.index, encoder.config.frame_size_px
        shards = range(len(index.shards)) if shards is None else shards
        parts = []
        total = int(index.sample_counts[shards.start : shards.stop].sum())
        bar = tqdm(total=total, desc="trunk features", disable=not table.progress)
        was_training = encoder.training
        encoder.eval()
        for k in shards:
            shard = index.shard(k)
            frames = np.concatenate([shard.frames(r) for r in range(len(shard.rollouts))])
            for chunk in np.array_split(frames, max(1, len(frames) // 256)):
                batch = torch.from_numpy(resize_frames(chunk, size)).to(device)
                parts.append(encoder.trunk(batch).half().cpu())
            bar.update(len(frames))
        bar.close()
        encoder.train(was_training)
        return cls(torch.cat(parts))

    def context(
        self, model: MapDreamModel, table: SampleTable, idx: torch.Tensor, device: torch.device
    ) -> StepContext:
        """The StepContext of samples `idx`, laid out as `pipeline.step` builds it; the frame
        encoder's token heads run here (differentiable), its trunk does not."""
        cfg, enc = model.config, model.frame_encoder
        idx_list = idx.tolist()
        current = enc.current(self.features[idx].to(device).float())
        rows = [table.history_rows(i) for i in idx_list]
        flat = [r for rs in rows for r in rs]
        past = enc.history(self.features[flat].to(device).float()) if flat else None
        per_frame = cfg.frame.history_grid**2
        histories, k = [], 0
        for rs in rows:
            histories.append(list(past[k : k + len(rs)]) if rs else [])
            k += len(rs)
        history, mask = pack_history(
            histories, cfg.history_frames, per_frame, current.shape[-1], device
        )
        pose = None
        if cfg.use_poses:
            past_poses = [table.past_poses(i) for i in idx_list]
            now = [table.poses[i] for i in idx_list]
            pose = pack_poses(past_poses, now, cfg.history_frames, per_frame, device)
        instructions = [table.instruction(i) for i in idx_list]
        ids, imask = model.tokenizer.encode_batch(instructions, cfg.instruction_max_tokens)
        return StepContext(ids.to(device), imask.to(device), history, mask, current, pose)


def cache_key(module: torch.nn.Module, fingerprint: str) -> str:
    """Digest of a module's weights and a fingerprint of the rows (`SampleTable.fingerprint`):
    what a cache made by that module from those rows is valid for."""
    h = hashlib.sha256(fingerprint.encode())
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def load_keyed(path: Path, key: str, name: str) -> torch.Tensor | None:
    """Tensor `name` of a safetensors file whose metadata "key" is `key`, else None."""
    if not path.is_file():
        return None
    with safe_open(str(path), "pt") as f:
        if (f.metadata() or {}).get("key") != key:
            return None
        return f.get_tensor(name)
