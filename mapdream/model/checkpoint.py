"""Checkpoints: a directory of safetensors, the config, the tokenizer and a manifest.

Layout (`FORMAT_VERSION` 1):
    config.json                 the ModelConfig
    <component>.safetensors     one per component (frame_encoder, bev_tokenizer, map_module, policy)
    tokenizer.json              the instruction tokenizer
    manifest.json               format and model version, sha256 and size of every file,
                                creation time, the command and git commit that made it
No pickle anywhere: loading reads JSON and raw tensors only. Loading verifies every hash
before touching the weights, so a truncated copy or a swapped file is refused with a clear
message. A checkpoint is also someone else's file (the server loads what an admin
announces), so every malformed one is a `CheckpointError`, never another exception: files
must be regular files directly inside the directory (no links, no paths in the manifest),
a safetensors header must fit its file, and every weight must be finite. Writing goes to a
temporary sibling directory that is renamed into place, so a reader never sees a
half-written checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file
from torch import nn

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CONFIG = "config.json"
# a header names each tensor's dtype, shape and offsets: a few hundred bytes per tensor, so
# 16 MiB is room for ~50,000 tensors; a larger one is a corrupt or hostile file
MAX_SAFETENSORS_HEADER_BYTES = 16 * 2**20
MAX_CONFIG_BYTES = 2**20  # config.json is a few kB


@dataclass(frozen=True)
class CheckpointLimits:
    """The largest checkpoint a loader accepts, checked before any weight is allocated.

    The defaults hold the compact model many times over and a 1B-parameter backbone in
    float32; a server sets its own (`MAPDREAM_MAX_CHECKPOINT_PARAMETERS`, `..._BYTES`).
    """

    max_parameters: int = 1_000_000_000
    max_bytes: int = 4 * 2**30  # all files together, as the manifest lists them

    def check_files(self, directory: Path, manifest: Manifest) -> None:
        """The files' total size (the manifest's, verified) and config.json's."""
        total = sum(entry["bytes"] for entry in manifest.files.values())
        if total > self.max_bytes:
            raise CheckpointError(
                f"checkpoint {directory} holds {total:,} bytes; this loader accepts at most "
                f"{self.max_bytes:,}"
            )
        config_bytes = manifest.files[CONFIG]["bytes"]
        if config_bytes > MAX_CONFIG_BYTES:
            raise CheckpointError(
                f"checkpoint {directory}: {CONFIG} has {config_bytes:,} bytes; at most "
                f"{MAX_CONFIG_BYTES:,}"
            )

    def check_parameters(self, directory: Path, count: int) -> None:
        if count > self.max_parameters:
            raise CheckpointError(
                f"checkpoint {directory}: its config.json builds a model of {count:,} "
                f"parameters; this loader accepts at most {self.max_parameters:,}"
            )


Shapes = dict[str, tuple[int, ...]]  # tensor name -> shape


class CheckpointError(ValueError):
    """A checkpoint directory is missing, incomplete, corrupt or incompatible."""


@dataclass(frozen=True)
class Manifest:
    """What `manifest.json` records."""

    format_version: int
    model_version: str
    created_at: str
    command: str
    git_commit: str
    files: dict[str, dict]  # name -> {"sha256": hex, "bytes": size}

    def to_json(self) -> str:
        return json.dumps(self.__dict__, indent=2, sort_keys=True)


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _git_commit() -> str:
    repo = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5
        )
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if out.returncode != 0:
        return "unknown"
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def write_checkpoint(
    directory: str | os.PathLike,
    config_json: str,
    components: dict[str, nn.Module],
    write_tokenizer,
    model_version: str,
    command: str | None = None,
) -> Path:
    """Write a checkpoint atomically; `write_tokenizer(dir)` saves the tokenizer files."""
    final = Path(directory)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    (tmp / CONFIG).write_text(config_json)
    for name, module in components.items():
        tensors = _own_storage(module.state_dict())
        save_file(tensors, tmp / f"{name}.safetensors", metadata={"component": name})
    write_tokenizer(tmp)
    files = {
        p.name: {"sha256": sha256_of(p), "bytes": p.stat().st_size}
        for p in sorted(tmp.iterdir())
        if p.is_file()
    }
    manifest = Manifest(
        format_version=FORMAT_VERSION,
        model_version=model_version,
        created_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        command=command if command is not None else " ".join(sys.argv),
        git_commit=_git_commit(),
        files=files,
    )
    (tmp / MANIFEST).write_text(manifest.to_json())
    if final.exists():  # replace: move the old one aside first so the swap is one rename
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old)
    else:
        tmp.rename(final)
    return final


def _own_storage(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """CPU copies of a state dict where no two tensors share memory: safetensors refuses
    shared tensors, and tied weights (a language model's embedding and head) share theirs.
    Each tied name gets its own copy; loading fills both names with the same values."""
    out, seen = {}, set()
    for k, v in state.items():
        t = v.detach().contiguous().cpu()
        ptr = t.untyped_storage().data_ptr() if t.numel() else None
        if ptr is not None and ptr in seen:
            t = t.clone()
        elif ptr is not None:
            seen.add(ptr)
        out[k] = t
    return out


def read_manifest(directory: str | os.PathLike) -> Manifest:
    """Parse and verify a checkpoint's manifest and every file it lists."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint {d} is not a directory")
    _refuse_links(d)
    path = d / MANIFEST
    try:
        data = json.loads(path.read_bytes())
        manifest = Manifest(**data)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {d} has no {MANIFEST}") from None
    except (ValueError, TypeError) as err:  # not UTF-8, not JSON, not the manifest's keys
        raise CheckpointError(
            f"checkpoint {d}: {MANIFEST} is not a valid manifest ({err})"
        ) from None
    if manifest.format_version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {d} has format_version {manifest.format_version!r}; "
            f"this MapDream reads {FORMAT_VERSION}"
        )
    if not isinstance(manifest.files, dict):
        raise CheckpointError(f"checkpoint {d}: {MANIFEST} 'files' is not a name -> entry map")
    for name, entry in manifest.files.items():
        _verify_file(d, name, entry)
    if CONFIG not in manifest.files:
        raise CheckpointError(f"checkpoint {d}: the manifest lists no {CONFIG}")
    return manifest


def _refuse_links(d: Path) -> None:
    """Refuse a checkpoint holding symbolic links: what they point to is outside its hashes."""
    links = sorted(p.name for p in d.iterdir() if p.is_symlink())
    if links:
        raise CheckpointError(
            f"checkpoint {d}: {', '.join(links)} is a symbolic link; a checkpoint holds "
            "regular files only"
        )


def _verify_file(d: Path, name: object, entry: object) -> None:
    """One manifest entry: a plain file name in `d`, its size and sha256 as recorded."""
    if not isinstance(name, str) or name in ("", ".", "..") or Path(name).name != name:
        raise CheckpointError(
            f"checkpoint {d}: the manifest lists {name!r}; expected file names inside the "
            "checkpoint (no paths)"
        )
    if not (
        isinstance(entry, dict)
        and isinstance(entry.get("sha256"), str)
        and isinstance(entry.get("bytes"), int)
    ):
        raise CheckpointError(
            f"checkpoint {d}: the manifest entry of {name} is {entry!r}; expected "
            '{"sha256": hex, "bytes": size}'
        )
    p = d / name
    if p.is_symlink() or not p.is_file():
        raise CheckpointError(
            f"checkpoint {d} is incomplete: {name} is listed in the manifest but missing"
        )
    size = p.stat().st_size
    if size != entry["bytes"]:
        raise CheckpointError(
            f"checkpoint {d}: {name} has {size} bytes, the manifest says "
            f"{entry['bytes']} (truncated copy?)"
        )
    if sha256_of(p) != entry["sha256"]:
        raise CheckpointError(
            f"checkpoint {d}: {name} does not match its sha256 in the manifest (corrupt file)"
        )


def load_component(directory: Path, name: str, module: nn.Module) -> None:
    """Load `<name>.safetensors` into `module`, strictly (shapes and keys must match).

    Tensors are read and copied one at a time, so loading needs the module's memory and one
    tensor more, not twice the module's (a paper-size model is 16 GB in float32). The module
    is a fresh one: on an error it is left half-loaded, for the caller to drop.

    Raises:
        CheckpointError: the file is missing, a link, not valid safetensors (a header that
            lies about its size, JSON that does not parse, offsets outside the file), has a
            non-finite weight, or does not fit the module.
    """
    path = directory / f"{name}.safetensors"
    if path.is_symlink() or not path.is_file():
        raise CheckpointError(f"checkpoint {directory} has no {path.name} (a regular file)")
    _check_header_length(path)
    own = module.state_dict()  # detached tensors sharing the module's storage
    try:
        with safe_open(str(path), framework="pt") as f:
            keys = list(f.keys())
            problems = _key_problems(own, keys)
            for key in keys if not problems else ():
                tensor = f.get_tensor(key)
                if tuple(tensor.shape) != tuple(own[key].shape):
                    problems.append(
                        f"size mismatch for {key}: the file has {list(tensor.shape)}, "
                        f"the model {list(own[key].shape)}"
                    )
                    continue
                _check_finite(directory, path.name, {key: tensor})
                with torch.no_grad():
                    own[key].copy_(tensor)
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(
            f"checkpoint {directory}: {path.name} is not a valid safetensors file: {err}"
        ) from None
    if problems:
        more = f" (and {len(problems) - 2} more)" if len(problems) > 2 else ""
        raise CheckpointError(
            f"checkpoint {directory}: {path.name} does not fit config.json: "
            + "; ".join(problems[:2])
            + more
        )


def _key_problems(own: dict[str, torch.Tensor], keys: list[str]) -> list[str]:
    """What a strict load would refuse: the module's keys the file lacks, and the file's
    keys the module lacks."""
    found = set(keys)
    missing = [k for k in own if k not in found]
    unexpected = [k for k in keys if k not in own]
    out = []
    if missing:
        out.append("missing key(s) " + ", ".join(missing[:5]))
    if unexpected:
        out.append("unexpected key(s) " + ", ".join(unexpected[:5]))
    return out


def _check_header_length(path: Path) -> int:
    """The safetensors header length (first 8 bytes, little-endian), which must fit the file."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
    length = int.from_bytes(head, "little") if len(head) == 8 else -1
    if not 0 < length <= min(size - 8, MAX_SAFETENSORS_HEADER_BYTES):
        raise CheckpointError(
            f"checkpoint {path.parent}: {path.name} is not a valid safetensors file: its "
            f"header length is {length} bytes, the file has {size}"
        )
    return length


def header_shapes(directory: Path, name: str) -> Shapes:
    """The tensor shapes `<name>.safetensors` declares, read from its header alone (no
    tensor is loaded). Raises CheckpointError for a missing file or a malformed header."""
    path = directory / f"{name}.safetensors"
    if path.is_symlink() or not path.is_file():
        raise CheckpointError(f"checkpoint {directory} has no {path.name} (a regular file)")
    length = _check_header_length(path)
    with open(path, "rb") as f:
        f.seek(8)
        raw = f.read(length)
    try:
        header = json.loads(raw)
        shapes = {
            key: tuple(int(n) for n in entry["shape"])
            for key, entry in header.items()
            if key != "__metadata__"
        }
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        raise CheckpointError(
            f"checkpoint {directory}: {path.name} has a malformed safetensors header ({err})"
        ) from None
    return shapes


def check_shapes(directory: Path, name: str, expected: Shapes, found: Shapes) -> None:
    """The tensors a config builds against the ones a file declares: the same names and
    shapes, or a CheckpointError naming the first differences."""
    if expected == found:
        return
    missing = sorted(set(expected) - set(found))
    extra = sorted(set(found) - set(expected))
    wrong = [
        f"{k}: config.json {expected[k]}, file {found[k]}"
        for k in sorted(set(expected) & set(found))
        if expected[k] != found[k]
    ]
    details = [f"missing {k}" for k in missing] + [f"unexpected {k}" for k in extra] + wrong
    more = f" (and {len(details) - 3} more)" if len(details) > 3 else ""
    raise CheckpointError(
        f"checkpoint {directory}: {name}.safetensors does not fit config.json: "
        + "; ".join(details[:3])
        + more
    )


def _check_finite(directory: Path, file_name: str, tensors: dict[str, torch.Tensor]) -> None:
    """Refuse NaN or infinite weights: such a model answers nothing useful, yet would run."""
    bad = [k for k, t in tensors.items() if t.is_floating_point() and not t.isfinite().all()]
    if bad:
        more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
        raise CheckpointError(
            f"checkpoint {directory}: {file_name} has non-finite (NaN or infinite) weights in "
            + ", ".join(bad[:3])
            + more
        )
