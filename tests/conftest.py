"""Suite-wide settings and fixtures.

One intra-op thread: tiny models run faster and steadier so on a shared 2-core machine.
"""

from __future__ import annotations

import pytest
import torch

from mapdream.model.mapdream_model import build_model
from mapdream.model.text_tokenizer import TextTokenizer
from tests.tiny_models import CORPUS, tiny_config

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tokenizer() -> TextTokenizer:
    """A small BPE tokenizer trained on a few instructions."""
    return TextTokenizer.train(CORPUS, vocab_size=320)


@pytest.fixture()
def tiny_model(tokenizer):
    """A freshly initialized tiny MapDream model (seeded)."""
    return build_model(tiny_config(tokenizer.vocab_size), tokenizer, seed=0).eval()
