"""The instruction tokenizer: no unknowns for any text, fixed special ids, head+tail truncation."""

from __future__ import annotations

import warnings

import pytest
import torch

from mapdream.model import text_tokenizer as tt
from mapdream.model.text_tokenizer import TextTokenizer

CORPUS = [
    "Walk past the blue sofa and stop next to the fridge in the kitchen.",
    "Exit the bedroom, turn left and go through the second door on the right.",
    "Go down the hallway and wait by the green plant in the dining room.",
    "Turn around, walk out of the bathroom and stop at the top of the stairs.",
] * 20

UNICODE_TEXTS = [
    "",
    "   ",
    "नमस्ते, बाएं मुड़ें और रसोई में रुकें।",  # Hindi
    "ఎడమవైపు తిరిగి వంటగదిలో ఆగండి",  # Telugu
    "go to the 🛋️ then 🚪➡️ stop 👍🏽",  # emoji, ZWJ-free modifiers
    "tab\there\nnew line\r\n\x00\x01\x07\x1b[0m\x7f end",  # control characters
    "厨房里的冰箱 右转",  # CJK, no spaces
    "اذهب إلى المطبخ",  # Arabic, right-to-left
    "e\u0301 zero\u200bwidth \ufeffbom \U0010ffff",  # combining mark, ZWSP, BOM, max code point
    "<STOP> <END> <pad> <bos> <cut>",  # special-token look-alikes are just text
]


@pytest.fixture(scope="module")
def tok() -> TextTokenizer:
    return TextTokenizer.train(CORPUS, vocab_size=320)


def test_english_round_trip(tok):
    for text in CORPUS[:4]:
        ids = tok.encode(text)
        assert ids and all(len(tt.SPECIAL_TOKENS) <= i < tok.vocab_size for i in ids)
        assert tok.decode(ids) == text.lower() == tok.normalize(text)
    assert len(tok.encode("the")) == 1  # merges learnt: the commonest word is one token


def test_normalization_policy(tok):
    assert tok.normalize("  Walk\n\tLEFT  ") == "walk left"
    assert tok.normalize("ﬁne Ａ") == "fine a"  # NFKC


def test_any_unicode_without_unknowns(tok):
    for text in UNICODE_TEXTS:
        ids = tok.encode(text)
        assert all(len(tt.SPECIAL_TOKENS) <= i < tok.vocab_size for i in ids), text
        assert tok.decode(ids) == tok.normalize(text), text
    assert tok.encode("") == []
    assert tok.encode_instruction("", 8) == [tt.BOS_ID, tt.EOS_ID]


def test_lone_surrogate_and_non_str(tok):
    assert tok.decode(tok.encode("a\ud800b")) == "a\ufffdb"
    with pytest.raises(ValueError, match="str"):
        tok.encode(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="sequence of strings"):
        tok.encode_batch("one string", 8)


def test_special_and_action_ids(tok):
    assert tok.pad_id == 0
    for i, name in enumerate(tt.SPECIAL_TOKENS):
        assert tok.token(i) == name
    assert tok.action_token_ids == (4, 5, 6, 7)
    assert tok.end_id == 8
    assert [tok.action_of(i) for i in (*tok.action_token_ids, tok.end_id, 0, 100)] == [
        0,
        1,
        2,
        3,
        None,
        None,
        None,
    ]
    chunk = [tok.action_token_ids[a] for a in (1, 1, 2)] + [tok.end_id]
    assert tok.decode(chunk, skip_special=False) == "<MOVE_FORWARD><MOVE_FORWARD><TURN_LEFT><END>"
    assert tok.decode(chunk) == ""
    assert not set(tok.encode("<STOP> <END>")) & set(range(len(tt.SPECIAL_TOKENS)))


def test_save_load_round_trip(tok, tmp_path):
    path = tok.save(tmp_path / "ckpt")
    assert path.name == "tokenizer.json" and path.read_text().startswith("{")
    back = TextTokenizer.load(tmp_path / "ckpt")
    assert back.vocab_size == tok.vocab_size
    assert back.action_token_ids == tok.action_token_ids and back.end_id == tok.end_id
    texts = [*CORPUS[:4], *UNICODE_TEXTS, " ".join(["stop"] * 300)]
    for text in texts:
        assert back.encode(text) == tok.encode(text)
    a, am = tok.encode_batch(texts, 24)
    b, bm = back.encode_batch(texts, 24)
    assert torch.equal(a, b) and torch.equal(am, bm)
    with pytest.raises(FileNotFoundError):
        TextTokenizer.load(tmp_path / "missing")


def test_load_rejects_foreign_layout(tok, tmp_path):
    path = tok.save(tmp_path)
    path.write_text(path.read_text().replace('"<STOP>"', '"<HALT>"'))
    with pytest.raises(ValueError, match="<STOP>"):
        TextTokenizer.load(tmp_path)


def test_training_is_deterministic(tok):
    again = TextTokenizer.train(CORPUS, vocab_size=320)
    assert again._tok.to_str() == tok._tok.to_str()
    with pytest.raises(ValueError, match="vocab_size"):
        TextTokenizer.train(CORPUS, vocab_size=100)


def test_truncation_keeps_head_and_tail(tok):
    words = [f"w{i}" for i in range(400)]
    text = "start in the bedroom " + " ".join(words) + " stop by the fridge"
    ids = tok.encode_instruction(text, 48)
    assert len(ids) <= 48
    assert ids[0] == tt.BOS_ID and ids[-1] == tt.EOS_ID and ids.count(tt.CUT_ID) == 1
    cut = ids.index(tt.CUT_ID)
    head, tail = tok.decode(ids[1:cut]), tok.decode(ids[cut + 1 : -1])
    assert head.startswith("start in the bedroom w0 w1")
    assert tail.endswith("w398 w399 stop by the fridge")
    assert head.split() == text.split()[: len(head.split())]  # whole words, in order
    assert tail.split() == text.split()[-len(tail.split()) :]
    head_n, tail_n = tt.head_tail_sizes(46)
    assert head_n - 5 <= len(ids[1:cut]) <= head_n  # about half each, less a partial word
    assert tail_n - 5 <= len(ids[cut + 1 : -1]) <= tail_n
    assert tok.encode_instruction(text, 48) == ids  # deterministic
    assert tt.head_tail_sizes(46) == (23, 22)


def test_truncation_edges(tok):
    text = "walk past the blue sofa"
    n = len(tok.encode(text))
    assert tok.encode_instruction(text, n + 2) == [tt.BOS_ID, *tok.encode(text), tt.EOS_ID]
    short = tok.encode_instruction(text, n + 1)
    assert len(short) <= n + 1 and tt.CUT_ID in short
    for max_tokens in range(tt.MIN_MAX_TOKENS, 12):
        ids = tok.encode_instruction(" ".join(["sofa"] * 50), max_tokens)
        assert len(ids) <= max_tokens and tt.CUT_ID in ids
    with pytest.raises(ValueError, match="max_tokens"):
        tok.encode_instruction(text, tt.MIN_MAX_TOKENS - 1)


def test_encode_batch_padding_and_mask(tok):
    texts = ["walk past the sofa", "", " ".join(["kitchen"] * 100)]
    ids, mask = tok.encode_batch(texts, 16)
    assert ids.shape == mask.shape == (3, 16)
    assert ids.dtype == torch.long and mask.dtype == torch.bool
    for b, text in enumerate(texts):
        row = tok.encode_instruction(text, 16)
        assert mask[b].sum() == len(row) and bool(mask[b, : len(row)].all())
        assert ids[b, : len(row)].tolist() == row
        assert bool((ids[b, len(row) :] == tt.PAD_ID).all())
    assert mask[1].sum() == 2  # an empty instruction is still <bos> <eos>, never all-padding
    assert tok.encode_batch([], 16)[0].shape == (0, 16)


def test_decode_rejects_bad_ids(tok):
    with pytest.raises(ValueError, match="out of range"):
        tok.decode([1, tok.vocab_size])
    assert tok.decode(torch.tensor(tok.encode("the sofa"))) == "the sofa"


def test_default_tokenizer_small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the real R2R-CE text may be absent
        tok = tt.train_default_tokenizer(512, n_scenes=3, episodes_per_scene=2)
    assert tok.vocab_size <= 512 and tok.action_token_ids == (4, 5, 6, 7)
    assert tok.decode(tok.encode("Walk into the kitchen.")) == "walk into the kitchen."
