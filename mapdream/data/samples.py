"""Step-level training samples on disk: shards of episode rollouts, and their readers.

Why: Stage 1 trains the policy on step-level state-action pairs from oracle and DAgger
rollouts ("Dataset Collection"; "Pre-training the VLN Policy": cross-entropy over the next
N = 3 actions) and the map module on GT BEV maps. A sample is (rollout, t); storing whole
rollouts keeps every frame once, and the history O_t of sample t is chosen at read time with
`pipeline.history_slots`, the function the served model uses. Shards are safetensors files
(no pickle) holding per-frame PNGs (lossless, ~3x on frames and ~6x on BEV maps, decodable
one frame at a time) concatenated with offsets, plus the rollouts' JSON in the header.
Format 2 adds an optional per-state `view` PNG (the current view's dense targets,
`mapdream.sim.bev.ViewTargets`: the frame encoder's pretraining targets, issue 17); format 1
shards, which have none, still read.
Shards are memory-mapped, so random access reads only the PNGs a sample needs. This module
needs no GL, so DataLoader workers stay light. See docs/samples-format.md.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from safetensors import safe_open
from safetensors.numpy import save_file
from torch.utils.data import IterableDataset, get_worker_info

from mapdream.pipeline import history_slots

FORMAT = "mapdream-samples/2"
READABLE_FORMATS = ("mapdream-samples/1", FORMAT)  # 1: no view targets
MANIFEST = "manifest.json"
KINDS = ("oracle", "dagger")


@dataclass
class Rollout:
    """One episode rollout, decoded: n states, each with the action taken there."""

    frames: np.ndarray  # (n, S, S, 3) uint8 RGB at state t
    bev: np.ndarray  # (n, B, B, 3) uint8 GT BEV at state t
    labels: np.ndarray  # (n, N) int8: the expert's next N actions from state t
    actions: np.ndarray  # (n,) int8: the action executed at state t
    poses: np.ndarray  # (n, 3) float32: x, z, heading_rad
    meta: dict  # episode_id, scene_id, instruction, kind, ... (JSON-serializable)
    view: np.ndarray | None = None  # (n, B, B, 3) uint8 view targets at state t (ViewTargets)


def encode_pngs(images: np.ndarray, level: int) -> list[bytes]:
    """Lossless PNGs of RGB-ordered (n, H, W, 3) uint8 images."""
    out = []
    for img in images:
        ok, buf = cv2.imencode(".png", img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])
        if not ok:
            raise RuntimeError("PNG encoding failed")
        out.append(buf.tobytes())
    return out


def decode_png(blob: np.ndarray) -> np.ndarray:
    """One RGB image from its PNG bytes."""
    return np.ascontiguousarray(cv2.imdecode(blob, cv2.IMREAD_COLOR)[..., ::-1])


class ShardWriter:
    """Accumulates encoded rollouts and writes them as one shard, atomically."""

    def __init__(self, png_level: int = 1) -> None:
        self.png_level = png_level
        self._png: dict[str, list[bytes]] = {"frames": [], "bev": [], "view": []}
        self._arrays: dict[str, list[np.ndarray]] = {"labels": [], "actions": [], "poses": []}
        self.metas: list[dict] = []

    def add(self, rollout: Rollout) -> None:
        """Encode one rollout into the shard (its raw frames may then be dropped)."""
        n = len(rollout.actions)
        shapes = (rollout.frames.shape[0], rollout.bev.shape[0], len(rollout.labels))
        if n == 0 or shapes != (n, n, n) or len(rollout.poses) != n:
            raise ValueError(f"a rollout needs n >= 1 states in every array, got {shapes}, {n}")
        if rollout.meta.get("kind") not in KINDS:
            raise ValueError(f"rollout kind must be one of {KINDS}, got {rollout.meta.get('kind')}")
        has_view = rollout.view is not None
        if self.metas and has_view != bool(self._png["view"]):
            raise ValueError("a shard's rollouts must all have view targets, or none")
        if has_view and rollout.view.shape != rollout.bev.shape:
            raise ValueError(f"view {rollout.view.shape}: expected the BEV's {rollout.bev.shape}")
        self._png["frames"] += encode_pngs(rollout.frames, self.png_level)
        self._png["bev"] += encode_pngs(rollout.bev, self.png_level)
        if has_view:
            self._png["view"] += encode_pngs(rollout.view, self.png_level)
        self._arrays["labels"].append(rollout.labels.astype(np.int8))
        self._arrays["actions"].append(rollout.actions.astype(np.int8))
        self._arrays["poses"].append(rollout.poses.astype(np.float32))
        self.metas.append({**rollout.meta, "n_states": n})

    def write(self, path: str | os.PathLike) -> int:
        """Write the shard to `path` (temp file + rename); returns its size in bytes."""
        if not self.metas:
            raise ValueError("an empty shard cannot be written")
        path = Path(path)
        counts = [m["n_states"] for m in self.metas]
        tensors = {
            "rollout_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
            **{k: np.concatenate(v) for k, v in self._arrays.items()},
        }
        for name, blobs in self._png.items():
            if not blobs:  # no view targets: the shard reads as one without them
                continue
            lengths = [len(b) for b in blobs]
            tensors[f"{name}_png"] = np.frombuffer(b"".join(blobs), np.uint8)
            tensors[f"{name}_offsets"] = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
        save_file(tensors, tmp, metadata={"format": FORMAT, "rollouts": json.dumps(self.metas)})
        os.replace(tmp, path)
        return path.stat().st_size


class Shard:
    """One shard file, memory-mapped: small arrays loaded, PNGs read and decoded on demand."""

    _SMALL = ("rollout_offsets", "frames_offsets", "bev_offsets", "labels", "actions", "poses")

    def __init__(self, path: str | os.PathLike, first_rollout: int = 0) -> None:
        self.path, self.first_rollout = Path(path), first_rollout
        f = self._file()
        header = f.metadata() or {}
        if header.get("format") not in READABLE_FORMATS:
            raise ValueError(
                f"{path}: not a shard of {READABLE_FORMATS} (format {header.get('format')!r})"
            )
        self.rollouts: list[dict] = json.loads(header["rollouts"])
        self.has_view = "view_png" in set(f.keys())  # format 2 with view targets
        small = self._SMALL + (("view_offsets",) if self.has_view else ())
        self._t = {k: f.get_tensor(k) for k in small}
        self.offsets = self._t["rollout_offsets"]

    def _file(self):
        """The open safetensors file (reopened after a pickle, e.g. in a spawned worker)."""
        if getattr(self, "_f", None) is None:
            self._f = safe_open(str(self.path), framework="numpy")
            keys = set(self._f.keys())
            names = [k for k in ("frames", "bev", "view") if f"{k}_png" in keys]
            self._png = {k: self._f.get_slice(f"{k}_png") for k in names}
        return self._f

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_f", "_png")}

    def _image(self, name: str, r: int, t: int) -> np.ndarray:
        self._file()
        i, off = self._row(r, t), self._t[f"{name}_offsets"]
        return decode_png(self._png[name][int(off[i]) : int(off[i + 1])])

    def __len__(self) -> int:
        """Number of samples (states) in the shard."""
        return int(self.offsets[-1])

    def _row(self, r: int, t: int) -> int:
        n = self.rollouts[r]["n_states"]
        if not 0 <= t < n:
            raise IndexError(f"state {t} out of range for a rollout of {n} states")
        return int(self.offsets[r]) + t

    def frame(self, r: int, t: int) -> np.ndarray:
        """RGB frame (S, S, 3) uint8 of rollout r at state t."""
        return self._image("frames", r, t)

    def bev(self, r: int, t: int) -> np.ndarray:
        """GT BEV map (B, B, 3) uint8 of rollout r at state t."""
        return self._image("bev", r, t)

    def view(self, r: int, t: int) -> np.ndarray:
        """View targets (B, B, 3) uint8 of rollout r at state t (ValueError if the shard has
        none: format 1, or written without them)."""
        if not self.has_view:
            raise ValueError(f"{self.path}: no view targets (collected before format 2)")
        return self._image("view", r, t)

    def rollout(self, r: int) -> Rollout:
        """Every state of rollout r, decoded (`view` None where the shard has none)."""
        n, a = self.rollouts[r]["n_states"], int(self.offsets[r])
        view = np.stack([self.view(r, t) for t in range(n)]) if self.has_view else None
        return Rollout(
            frames=self.frames(r),
            bev=np.stack([self.bev(r, t) for t in range(n)]),
            labels=self._t["labels"][a : a + n].copy(),
            actions=self._t["actions"][a : a + n].copy(),
            poses=self._t["poses"][a : a + n].copy(),
            meta=dict(self.rollouts[r]),
            view=view,
        )

    def frames(self, r: int) -> np.ndarray:
        """Every RGB frame of rollout r, decoded: (n, S, S, 3) uint8."""
        return np.stack([self.frame(r, t) for t in range(self.rollouts[r]["n_states"])])

    def sample(self, r: int, t: int, history_frames: int = 8, frames: bool = True) -> dict:
        """The training sample (rollout r, state t) as a dict of tensors (plus strings).

        frames=False leaves out the images of o_t and O_t ("frame", "history"), for readers
        that look frame features up by (rollout, t) instead of decoding them. "view" (the
        view targets) is there only if the shard has them (`has_view`).
        """
        i = self._row(r, t)
        slots = history_slots(t, history_frames)
        index = np.full(history_frames, -1, np.int64)
        index[: len(slots)] = slots
        meta = self.rollouts[r]
        images = {}
        if frames:
            current = self.frame(r, t)
            history = np.zeros((history_frames, *current.shape), np.uint8)
            for k, j in enumerate(slots):
                history[k] = self.frame(r, j)
            images = {"frame": torch.from_numpy(current), "history": torch.from_numpy(history)}
        if self.has_view:
            images["view"] = torch.from_numpy(self.view(r, t))
        return {
            **images,
            "history_mask": torch.from_numpy(index >= 0),
            "history_index": torch.from_numpy(index),
            "bev": torch.from_numpy(self.bev(r, t)),
            "labels": torch.from_numpy(self._t["labels"][i].astype(np.int64)),
            "action": torch.tensor(int(self._t["actions"][i])),
            "pose": torch.from_numpy(self._t["poses"][i].copy()),
            "t": torch.tensor(t),
            "rollout": torch.tensor(self.first_rollout + r),
            "episode_id": torch.tensor(int(meta["episode_id"])),
            "instruction": meta["instruction"],
            "kind": meta["kind"],
        }


def read_manifest(directory: str | os.PathLike) -> dict:
    """The manifest of a sample directory (FileNotFoundError naming the folder if absent)."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"{directory}: no {MANIFEST}; collect samples with `mapdream-trainer collect`"
        )
    manifest = json.loads(path.read_text())
    if manifest.get("format") not in READABLE_FORMATS:
        raise ValueError(f"{path}: format {manifest.get('format')!r}, expected {READABLE_FORMATS}")
    return manifest


def sample_dirs(data: str | os.PathLike | list) -> list[Path]:
    """The collected directories of `data`: a path, a comma-separated list of paths, or a list
    (e.g. the first collection plus a DAgger round of the learned policy)."""
    if isinstance(data, (list, tuple)):
        return [Path(d) for d in data]
    return [Path(d.strip()) for d in str(data).split(",") if d.strip()]


class SampleShards:
    """Every sample of one or more collected directories, with random access to (rollout, t).

    Several directories read as one set: their shards in the order given, each directory's
    in manifest order.
    """

    def __init__(self, directory: str | os.PathLike | list, history_frames: int = 8) -> None:
        self.directories = sample_dirs(directory)
        if not self.directories:
            raise ValueError("no sample directory given")
        self.history_frames = history_frames
        self.manifests = [read_manifest(d) for d in self.directories]
        self.shards: list[dict] = [
            {**entry, "path": d / entry["file"]}
            for d, m in zip(self.directories, self.manifests, strict=True)
            for entry in sorted(m["shards"], key=lambda s: s["index"])
        ]
        self.rollout_counts = np.array([s["rollouts"] for s in self.shards], np.int64)
        self.sample_counts = np.array([s["samples"] for s in self.shards], np.int64)
        self._rollout_starts = np.concatenate([[0], np.cumsum(self.rollout_counts)])
        self._sample_starts = np.concatenate([[0], np.cumsum(self.sample_counts)])
        self._open: dict[int, Shard] = {}

    def __len__(self) -> int:
        """Number of samples."""
        return int(self._sample_starts[-1])

    def fingerprint(self) -> str:
        """A digest of the manifests: equal for the same collected samples."""
        h = hashlib.sha256()
        for d in self.directories:
            h.update((d / MANIFEST).read_bytes())
        return h.hexdigest()

    @property
    def n_rollouts(self) -> int:
        return int(self._rollout_starts[-1])

    @property
    def has_view(self) -> bool:
        """Whether every shard has view targets (every sample then has a "view")."""
        return all(self.shard(k).has_view for k in range(len(self.shards)))

    def rollout_rows(self) -> np.ndarray:
        """Sample index of state 0 of every global rollout: sample (rollout, t) is row + t."""
        starts = [
            self.shard(k).offsets[:-1] + self._sample_starts[k] for k in range(len(self.shards))
        ]
        return np.concatenate(starts).astype(np.int64)

    def shard(self, k: int) -> Shard:
        """The k-th shard (in manifest order), opened once (memory-mapped, so cheap to keep)."""
        if k not in self._open:
            self._open[k] = Shard(self.shards[k]["path"], int(self._rollout_starts[k]))
        return self._open[k]

    def _locate_rollout(self, rollout: int) -> tuple[int, int]:
        if not 0 <= rollout < self.n_rollouts:
            raise IndexError(f"rollout {rollout} out of range (0..{self.n_rollouts - 1})")
        k = int(np.searchsorted(self._rollout_starts, rollout, side="right")) - 1
        return k, rollout - int(self._rollout_starts[k])

    def rollout(self, rollout: int) -> Rollout:
        """Global rollout index -> the decoded rollout."""
        k, r = self._locate_rollout(rollout)
        return self.shard(k).rollout(r)

    def frame(self, rollout: int, t: int) -> np.ndarray:
        """RGB frame (S, S, 3) uint8 at state t of the global rollout index `rollout`."""
        k, r = self._locate_rollout(rollout)
        return self.shard(k).frame(r, t)

    def bev(self, rollout: int, t: int) -> np.ndarray:
        """GT BEV map (B, B, 3) uint8 at state t of the global rollout index `rollout`."""
        k, r = self._locate_rollout(rollout)
        return self.shard(k).bev(r, t)

    def view(self, rollout: int, t: int) -> np.ndarray:
        """View targets (B, B, 3) uint8 at state t of the global rollout index `rollout`."""
        k, r = self._locate_rollout(rollout)
        return self.shard(k).view(r, t)

    @property
    def has_views(self) -> bool:
        """Whether every shard holds view targets (the frame encoder's pretraining)."""
        return all(self.shard(k).has_view for k in range(len(self.shards)))

    def sample(self, rollout: int, t: int) -> dict:
        """The sample at state t of the global rollout index `rollout`."""
        k, r = self._locate_rollout(rollout)
        return self.shard(k).sample(r, t, self.history_frames)

    def __getitem__(self, i: int) -> dict:
        """The i-th sample (shards in order, rollouts in order, t ascending)."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range (0..{len(self) - 1})")
        k = int(np.searchsorted(self._sample_starts, i, side="right")) - 1
        shard = self.shard(k)
        row = i - int(self._sample_starts[k])
        r = int(np.searchsorted(shard.offsets, row, side="right")) - 1
        return shard.sample(r, row - int(shard.offsets[r]), self.history_frames)


class StepSampleDataset(IterableDataset):
    """Streams samples: shards split over DDP ranks and DataLoader workers, buffer-shuffled."""

    def __init__(
        self,
        directory: str | os.PathLike | list,
        history_frames: int = 8,
        shuffle: bool = True,
        buffer_size: int = 2048,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        frames: bool = True,
    ) -> None:
        if not 0 <= rank < world_size:
            raise ValueError(f"rank must be in [0, world_size), got {rank} of {world_size}")
        self.index = SampleShards(directory, history_frames)
        self.shuffle, self.buffer_size, self.seed = shuffle, max(buffer_size, 1), seed
        self.rank, self.world_size = rank, world_size
        self.frames = frames  # False: no images of o_t, O_t (see Shard.sample)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Reshuffle for `epoch` (call before iterating, as with DistributedSampler)."""
        self.epoch = epoch

    def _shard_order(self) -> list[int]:
        n = len(self.index.shards)
        if not self.shuffle:
            return list(range(n))
        return np.random.default_rng([self.seed, self.epoch]).permutation(n).tolist()

    def rank_shards(self) -> list[int]:
        """Shards this rank reads this epoch (every world_size-th of the epoch's order)."""
        return self._shard_order()[self.rank :: self.world_size]

    def __len__(self) -> int:
        """Samples this rank yields this epoch (ranks may differ by about a shard)."""
        return int(sum(self.index.sample_counts[k] for k in self.rank_shards()))

    def __iter__(self):
        """Yield this worker's samples once each."""
        info = get_worker_info()
        wid, n_workers = (0, 1) if info is None else (info.id, info.num_workers)
        mine = self.rank_shards()[wid::n_workers]
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, wid, 1])
        buffer: list[tuple[Shard, int, int]] = []
        for k in mine:
            shard = self.index.shard(k)
            for r, meta in enumerate(shard.rollouts):
                for t in range(meta["n_states"]):
                    if not self.shuffle:
                        yield shard.sample(r, t, self.index.history_frames, self.frames)
                        continue
                    buffer.append((shard, r, t))
                    if len(buffer) >= self.buffer_size:
                        j = int(rng.integers(len(buffer)))
                        buffer[j], buffer[-1] = buffer[-1], buffer[j]
                        s, rr, tt = buffer.pop()
                        yield s.sample(rr, tt, self.index.history_frames, self.frames)
        for j in rng.permutation(len(buffer)).tolist():
            s, rr, tt = buffer[j]
            yield s.sample(rr, tt, self.index.history_frames, self.frames)
