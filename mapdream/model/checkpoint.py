"""Checkpoints: a directory of safetensors, the config, the tokenizer and a manifest.

Layout (`FORMAT_VERSION` 1):
    config.json                 the ModelConfig
    <component>.safetensors     one per component (frame_encoder, bev_tokenizer, map_module, policy)
    tokenizer.json              the instruction tokenizer
    manifest.json               format and model version, sha256 and size of every file,
                                creation time, the command and git commit that made it
No pickle anywhere: loading reads JSON and raw tensors only. Loading verifies every hash
before touching the weights, so a truncated copy or a swapped file is refused with a clear
message. Writing goes to a temporary sibling directory that is renamed into place, so a
reader never sees a half-written checkpoint.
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

from safetensors.torch import load_file, save_file
from torch import nn

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CONFIG = "config.json"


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
        tensors = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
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


def read_manifest(directory: str | os.PathLike) -> Manifest:
    """Parse and verify a checkpoint's manifest and every file it lists."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"checkpoint {d} is not a directory")
    path = d / MANIFEST
    try:
        data = json.loads(path.read_text())
        manifest = Manifest(**data)
    except FileNotFoundError:
        raise CheckpointError(f"checkpoint {d} has no {MANIFEST}") from None
    except (json.JSONDecodeError, TypeError) as err:
        raise CheckpointError(
            f"checkpoint {d}: {MANIFEST} is not a valid manifest ({err})"
        ) from None
    if manifest.format_version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {d} has format_version {manifest.format_version}; "
            f"this MapDream reads {FORMAT_VERSION}"
        )
    for name, entry in manifest.files.items():
        p = d / name
        if not p.is_file():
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
    if CONFIG not in manifest.files:
        raise CheckpointError(f"checkpoint {d}: the manifest lists no {CONFIG}")
    return manifest


def load_component(directory: Path, name: str, module: nn.Module) -> None:
    """Load `<name>.safetensors` into `module`, strictly (shapes and keys must match)."""
    path = directory / f"{name}.safetensors"
    if not path.is_file():
        raise CheckpointError(f"checkpoint {directory} has no {path.name}")
    try:
        module.load_state_dict(load_file(path), strict=True)
    except RuntimeError as err:
        details = [line.strip() for line in str(err).splitlines()[1:] if line.strip()]
        more = f" (and {len(details) - 2} more)" if len(details) > 2 else ""
        raise CheckpointError(
            f"checkpoint {directory}: {path.name} does not fit config.json: "
            + "; ".join(details[:2])
            + more
        ) from None
