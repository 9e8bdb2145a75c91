"""Trainer test fixtures shared by the evaluator's and the probe's tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapdream.sim.r2r_format import InstructionVocab, write_split
from mapdream.sim.splits import get_split, iter_split


@pytest.fixture(scope="module")
def pairs():
    """The tiny split: the first two val_unseen episodes (one house)."""
    return list(iter_split(get_split("val_unseen", n_scenes=1, episodes_per_scene=2)))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory, pairs) -> Path:
    """The tiny split written as val_unseen.json.gz / val_unseen_gt.json.gz."""
    d = tmp_path_factory.mktemp("data")
    episodes = [e for e, _ in pairs]
    vocab = InstructionVocab.from_texts(e.instruction_text for e in episodes)
    write_split(d, "val_unseen", episodes, {e.episode_id: g for e, g in pairs}, vocab)
    return d
