"""Corrupt copies of a checkpoint, each broken in one way a tester (or a bad copy) breaks it.

Every variant but `sha_mismatch` rewrites the manifest to match the broken files, so the
hashes alone do not catch it: the loader's own checks must.
"""

from __future__ import annotations

import json
import shutil
import struct
from collections.abc import Callable
from pathlib import Path

from safetensors.torch import load_file, save_file

from mapdream.model.checkpoint import MANIFEST, sha256_of

POLICY = "policy.safetensors"


def rehash(d: Path) -> None:
    """Make the manifest agree with the files as they are now."""
    manifest = json.loads((d / MANIFEST).read_text())
    for name in manifest["files"]:
        p = d / name
        if p.is_file():
            manifest["files"][name] = {"sha256": sha256_of(p), "bytes": p.stat().st_size}
    (d / MANIFEST).write_text(json.dumps(manifest))


def _header(p: Path) -> tuple[int, bytes, bytes]:
    data = p.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    return n, data[8 : 8 + n], data[8 + n :]


def _rewrite_header(p: Path, header: bytes) -> None:
    _, _, rest = _header(p)
    p.write_bytes(struct.pack("<Q", len(header)) + header + rest)


def _edit_first_tensor(p: Path, **fields: object) -> None:
    _, header, _ = _header(p)
    meta = json.loads(header)
    name = next(k for k in meta if k != "__metadata__")
    meta[name].update(fields)
    _rewrite_header(p, json.dumps(meta).encode())


def _fill_weights(p: Path, value: float) -> None:
    tensors = load_file(p)
    save_file({k: v.fill_(value) if v.is_floating_point() else v for k, v in tensors.items()}, p)


def _symlink_outside(d: Path) -> None:
    outside = d.parent / f"{d.name}-outside.safetensors"
    shutil.copy(d / POLICY, outside)
    (d / POLICY).unlink()
    (d / POLICY).symlink_to(outside)


def _manifest_path_outside(d: Path) -> None:
    manifest = json.loads((d / MANIFEST).read_text())
    manifest["files"]["../escape.json"] = manifest["files"]["config.json"]
    (d.parent / "escape.json").write_text((d / "config.json").read_text())
    (d / MANIFEST).write_text(json.dumps(manifest))


def _flip_byte(p: Path) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _overflowing(p: Path) -> None:
    """Finite weights that overflow to infinity in the forward pass."""
    tensors = load_file(p)
    save_file({k: v * 1e30 if v.is_floating_point() else v for k, v in tensors.items()}, p)


# name -> (what it breaks, applied to the checkpoint copy, rehash after?)
def _edit_config(d: Path, section: str, **fields: object) -> None:
    """A config.json that lies about a size: the weights stay as they were."""
    config = json.loads((d / "config.json").read_text())
    config[section].update(fields)
    (d / "config.json").write_text(json.dumps(config))


VARIANTS: dict[str, tuple[Callable[[Path], None], bool]] = {
    # issue 39: without a check before allocating, 26 s and 9 GB to refuse
    "config_d_model_1e6": (lambda d: _edit_config(d, "map_module", d_model=10**6), True),
    "config_d_model_4096": (lambda d: _edit_config(d, "map_module", d_model=4096), True),
    "config_layers_1e9": (lambda d: _edit_config(d, "policy", n_layers=10**9), True),
    "config_max_len_1e12": (lambda d: _edit_config(d, "policy", max_len=10**12), True),
    "truncated": (lambda d: (d / POLICY).write_bytes((d / POLICY).read_bytes()[:5000]), True),
    "header_2_62": (
        lambda d: (d / POLICY).write_bytes(
            struct.pack("<Q", 2**62) + (d / POLICY).read_bytes()[8:]
        ),
        True,
    ),
    "header_not_json": (
        lambda d: _rewrite_header(d / POLICY, b"{" + b"x" * (_header(d / POLICY)[0] - 1)),
        True,
    ),
    "header_json_list": (lambda d: _rewrite_header(d / POLICY, b"[1, 2, 3]"), True),
    "header_not_utf8": (lambda d: _rewrite_header(d / POLICY, b"\xff\xfe" * 8), True),
    "offsets_past_the_end": (
        lambda d: _edit_first_tensor(d / POLICY, data_offsets=[0, 10**12]),
        True,
    ),
    "unknown_dtype": (lambda d: _edit_first_tensor(d / POLICY, dtype="Q99"), True),
    "symlink_outside": (_symlink_outside, True),
    "manifest_path_outside": (_manifest_path_outside, False),
    "manifest_entry_wrong_type": (
        lambda d: (d / MANIFEST).write_text(
            json.dumps(json.loads((d / MANIFEST).read_text()) | {"files": {"config.json": 7}})
        ),
        False,
    ),
    "manifest_not_utf8": (lambda d: (d / MANIFEST).write_bytes(b"\xff\xfe{}"), False),
    "config_a_list": (lambda d: (d / "config.json").write_text("[1, 2]"), True),
    "sha_mismatch": (lambda d: _flip_byte(d / POLICY), False),
    "nan_weights": (lambda d: _fill_weights(d / POLICY, float("nan")), True),
    "inf_weights": (lambda d: _fill_weights(d / POLICY, float("inf")), True),
    "overflowing_warm_up": (lambda d: _overflowing(d / "frame_encoder.safetensors"), True),
}


def corrupt_copy(good: Path, out: Path, variant: str) -> Path:
    """A copy of the checkpoint `good` at `out`, broken as `variant` says."""
    mutate, consistent = VARIANTS[variant]
    d = shutil.copytree(good, out)
    mutate(d)
    if consistent:
        rehash(d)
    return d
