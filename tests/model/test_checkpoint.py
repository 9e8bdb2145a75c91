"""Checkpoints: round trip, manifest, and refusal of corrupt or truncated copies."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from mapdream.model.checkpoint import CheckpointError, CheckpointLimits, read_manifest, sha256_of
from mapdream.model.mapdream_model import COMPONENTS, MapDreamModel
from tests.tiny_models import random_context


@pytest.fixture()
def saved(tiny_model, tmp_path):
    return tiny_model.save(tmp_path / "ckpt", version="v-test", command="pytest")


def test_layout_and_manifest(saved):
    names = {p.name for p in saved.iterdir()}
    assert names == {"config.json", "manifest.json", "tokenizer.json"} | {
        f"{c}.safetensors" for c in COMPONENTS
    }
    manifest = read_manifest(saved)
    assert manifest.model_version == "v-test" and manifest.command == "pytest"
    assert set(manifest.files) == names - {"manifest.json"}
    assert all(len(f["sha256"]) == 64 for f in manifest.files.values())
    assert not any(p.name.startswith(".") for p in saved.parent.iterdir())  # no temp left


def test_round_trip_gives_bit_identical_outputs(tiny_model, saved):
    loaded = MapDreamModel.load(saved)
    assert loaded.version == "v-test" and loaded.config == tiny_model.config
    ctx = random_context(tiny_model.config, batch=2)
    a, b = tiny_model.map_module.generate(ctx), loaded.map_module.generate(ctx)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.logprobs, b.logprobs)
    codes = tiny_model.bev_tokenizer.embed_codes(a.tokens)
    pa = tiny_model.policy.generate(ctx, codes)
    pb = loaded.policy.generate(ctx, loaded.bev_tokenizer.embed_codes(b.tokens))
    assert torch.equal(pa.logprobs, pb.logprobs)
    assert torch.equal(
        tiny_model.bev_tokenizer.decode(a.tokens), loaded.bev_tokenizer.decode(b.tokens)
    )


def test_truncated_file_is_refused(saved):
    path = saved / "policy.safetensors"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="policy.safetensors has .* bytes.*truncated"):
        MapDreamModel.load(saved)


def test_corrupt_file_is_refused(saved):
    path = saved / "map_module.safetensors"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="map_module.safetensors does not match its sha256"):
        MapDreamModel.load(saved)


def test_missing_pieces_are_refused(saved, tmp_path):
    (saved / "frame_encoder.safetensors").unlink()
    with pytest.raises(CheckpointError, match="frame_encoder.safetensors is listed .* but missing"):
        MapDreamModel.load(saved)
    with pytest.raises(CheckpointError, match="not a directory"):
        MapDreamModel.load(tmp_path / "nothing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match="has no manifest.json"):
        MapDreamModel.load(empty)


def test_mismatched_config_is_refused(saved, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(saved, other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["map_module"]["d_model"] = 48
    (other / "config.json").write_text(json.dumps(cfg, indent=2, sort_keys=True))
    with pytest.raises(CheckpointError, match="config.json (has .* bytes|does not match)"):
        MapDreamModel.load(other)
    # a manifest that vouches for the edited config: the weights still do not fit it
    manifest = json.loads((other / "manifest.json").read_text())
    path = other / "config.json"
    manifest["files"]["config.json"] = {"sha256": sha256_of(path), "bytes": path.stat().st_size}
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        CheckpointError, match=r"\.safetensors does not fit config.json: .*config.json \(48"
    ):
        MapDreamModel.load(other)


def _vouched_config(saved, out, **edits) -> None:
    """A copy of `saved` whose config.json says `edits` (section -> fields), rehashed."""
    shutil.copytree(saved, out)
    cfg = json.loads((out / "config.json").read_text())
    for section, fields in edits.items():
        cfg[section].update(fields)
    (out / "config.json").write_text(json.dumps(cfg))
    manifest = json.loads((out / "manifest.json").read_text())
    for name in manifest["files"]:
        p = out / name
        manifest["files"][name] = {"sha256": sha256_of(p), "bytes": p.stat().st_size}
    (out / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("edits", "message"),
    [
        ({"map_module": {"d_model": 10**6}}, "parameters; this loader accepts at most"),
        ({"map_module": {"d_model": 4096}}, "does not fit config.json"),
        ({"policy": {"n_layers": 10**9}}, "more than the .* tensors its files hold"),
        ({"policy": {"max_len": 10**12}}, "parameters; this loader accepts at most"),
    ],
)
def test_a_config_that_lies_about_sizes_is_refused_before_any_weight_exists(
    saved, tmp_path, monkeypatch, edits, message
):
    """Issue 39: d_model 10^6 built 9 GB of model before a shape check refused it."""
    built = []
    real_init = MapDreamModel.__init__

    def counting_init(self, *args, **kwargs):
        built.append(str(torch.get_default_device()))
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(MapDreamModel, "__init__", counting_init)
    _vouched_config(saved, tmp_path / "lies", **edits)
    with pytest.raises(CheckpointError, match=message):
        MapDreamModel.load(tmp_path / "lies")
    assert all(device == "meta" for device in built), built


def test_limits_bound_parameters_and_bytes(saved):
    total = sum(f["bytes"] for f in read_manifest(saved).files.values())
    n = sum(MapDreamModel.load(saved).n_parameters().values())
    assert MapDreamModel.load(saved, limits=CheckpointLimits(n, total)).version == "v-test"
    with pytest.raises(CheckpointError, match=f"{n:,} parameters; .* at most {n - 1:,}"):
        MapDreamModel.load(saved, limits=CheckpointLimits(max_parameters=n - 1))
    with pytest.raises(CheckpointError, match=f"holds {total:,} bytes"):
        MapDreamModel.load(saved, limits=CheckpointLimits(max_bytes=total - 1))
