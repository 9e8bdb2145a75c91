"""Episode files in R2R-CE's exact `json.gz` format, read and written.

Why: our synthetic episodes must be readable by anything that reads R2R-CE (habitat-lab,
VLN-CE), and the real val_unseen files are our reference for format and statistics, so both
go through one reader that validates and one writer that emits exactly that structure.
Tokenization reproduces habitat's `tokenize` (lower-case, ',' and '?' dropped, split on
runs of characters other than word characters and '-'), which the real file was built with.
See docs/episode-format.md.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from mapdream.sim.episode import Action, Episode, EpisodeGT

PAD_TOKEN, UNK_TOKEN = "<pad>", "<unk>"
PAD_INDEX, UNK_INDEX = 0, 1
MAX_INSTRUCTION_TOKENS = 200
REFERENCE_DIR_ENV = "MAPDREAM_R2R_REFERENCE_DIR"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_REFERENCE_DIR = Path(os.path.normpath(REPO_ROOT / ".." / "shared" / "data" / "r2r_ce_v1-3"))
VOCAB_KEYS = ("word_list", "word2idx_dict", "stoi", "itos", "num_vocab", "UNK_INDEX", "PAD_INDEX")
EPISODE_KEYS = (  # in the real file's order
    *("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation"),
    *("info", "goals", "instruction", "reference_path"),
)
INSTRUCTION_KEYS = ("instruction_text", "instruction_tokens")
GT_KEYS = ("locations", "actions", "forward_steps")
_SPLIT_RE = re.compile(r"([^\w-]+)")
_REMOVED_CHARS = (",", "?")


class EpisodeFileError(ValueError):
    """An episode / ground-truth file (or data about to be written) is not valid R2R-CE."""


class ReferenceDataNotFoundError(FileNotFoundError):
    """The real R2R-CE reference files are not where we looked."""


def tokenize(text: str) -> list[str]:
    """Split an instruction into R2R-CE words, as habitat's `tokenize` does."""
    text = text.lower()
    for ch in _REMOVED_CHARS:
        text = text.replace(ch, "")
    return [t.strip() for t in _SPLIT_RE.split(text) if t.strip()]


@dataclass(frozen=True)
class InstructionVocab:
    """The file's `instruction_vocab`: '<pad>'=0, '<unk>'=1, then the words sorted."""

    word_list: tuple[str, ...]
    stoi: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        """Check the special tokens and build the word-to-index map."""
        words = tuple(self.word_list)
        if words[:2] != (PAD_TOKEN, UNK_TOKEN) or len(set(words)) != len(words):
            raise EpisodeFileError(
                f"word_list must start with '<pad>', '<unk>' and have no duplicates, "
                f"got {_kind(list(words))}"
            )
        object.__setattr__(self, "word_list", words)
        object.__setattr__(self, "stoi", {w: i for i, w in enumerate(words)})

    @classmethod
    def from_texts(cls, texts: Iterable[str]) -> InstructionVocab:
        """The vocabulary of every token in `texts`."""
        words = {w for text in texts for w in tokenize(text)} - {PAD_TOKEN, UNK_TOKEN}
        return cls((PAD_TOKEN, UNK_TOKEN, *sorted(words)))

    def encode(self, text: str, max_len: int = MAX_INSTRUCTION_TOKENS) -> list[int]:
        """Token ids of `text`, unknown words as '<unk>', truncated / zero-padded to max_len."""
        ids = [self.stoi.get(w, UNK_INDEX) for w in tokenize(text)][:max_len]
        return ids + [PAD_INDEX] * (max_len - len(ids))

    def decode(self, tokens: Sequence[int]) -> list[str]:
        """The words of `tokens`, padding dropped."""
        return [self.word_list[i] for i in tokens if i != PAD_INDEX]

    def to_dict(self) -> dict:
        """The file's `instruction_vocab` dict, with all its keys."""
        words = list(self.word_list)
        return {
            "word_list": words,
            "word2idx_dict": dict(self.stoi),
            "stoi": dict(self.stoi),
            "itos": list(words),
            "num_vocab": len(words),
            "UNK_INDEX": UNK_INDEX,
            "PAD_INDEX": PAD_INDEX,
        }

    @classmethod
    def from_dict(cls, data: object) -> InstructionVocab:
        """Parse and check an `instruction_vocab` dict."""
        data = _need(data, VOCAB_KEYS, "instruction_vocab")
        words = data["word_list"]
        ok = isinstance(words, list) and all(isinstance(w, str) for w in words)
        _check(ok, "instruction_vocab.word_list", "a list of strings", words)
        vocab = cls(tuple(words))
        ref = vocab.to_dict()
        for key in VOCAB_KEYS[1:]:
            _check(
                data[key] == ref[key], f"instruction_vocab.{key}", "to match word_list", data[key]
            )
        return vocab


def _kind(value: object) -> str:
    """A short description of a value for error messages."""
    text = repr(value)
    return f"{type(value).__name__} {text[:60]}{'...' if len(text) > 60 else ''}"


def _is_num(value: object) -> bool:
    """True for a finite JSON number (bool, NaN and infinities excluded)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_int(value: object) -> bool:
    """True for a JSON integer (bool excluded)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _check(ok: bool, where: str, expected: str, value: object) -> None:
    """Raise an EpisodeFileError saying what was expected and what was given, unless `ok`."""
    if not ok:
        raise EpisodeFileError(f"{where}: expected {expected}, got {_kind(value)}")


def _vec(value: object, n: int, where: str) -> list[float]:
    """`value` as n floats, or an error naming `where`."""
    ok = isinstance(value, list) and len(value) == n and all(_is_num(v) for v in value)
    _check(ok, where, f"a list of {n} numbers", value)
    return [float(v) for v in value]  # type: ignore[union-attr]


def _need(record: object, keys: Sequence[str], where: str) -> dict:
    """`record` as a dict holding `keys`, or an error naming the first missing one."""
    _check(isinstance(record, dict), where, "a JSON object", record)
    for key in keys:
        if key not in record:  # type: ignore[operator]
            raise EpisodeFileError(f"{where}: missing required key '{key}' (expected {list(keys)})")
    return record  # type: ignore[return-value]


# Optional keys inside `info` that our synthetic episodes add: (check, what is expected).
_INFO_EXTRAS: dict[str, tuple[Callable[[object], bool], str]] = {
    "landmark_object_ids": (
        lambda v: isinstance(v, list) and all(_is_int(i) for i in v),
        "a list of integer object ids",
    ),
    "dataset": (lambda v: v in ("r2r", "rxr"), "'r2r' or 'rxr'"),
    "scene_seed": (_is_int, "an integer"),
}


def _parse_episode(rec: object, where: str) -> Episode:
    """One validated episode record as an Episode."""
    if isinstance(rec, dict) and "episode_id" in rec:
        where = f"{where} (episode_id {rec['episode_id']!r})"
    rec = _need(rec, EPISODE_KEYS, where)
    for key in ("episode_id", "trajectory_id"):
        _check(_is_int(rec[key]), f"{where}: {key}", "an integer", rec[key])
    _check(isinstance(rec["scene_id"], str), f"{where}: scene_id", "a string", rec["scene_id"])
    info = _need(rec["info"], ("geodesic_distance",), f"{where}: info")
    geo = info["geodesic_distance"]
    _check(_is_num(geo), f"{where}: info.geodesic_distance", "a number (metres)", geo)
    for key, (ok, expected) in _INFO_EXTRAS.items():
        if key in info:
            _check(ok(info[key]), f"{where}: info.{key}", expected, info[key])
    goals = rec["goals"]
    _check(isinstance(goals, list) and len(goals) > 0, f"{where}: goals", "a non-empty list", goals)
    parsed_goals = []
    for j, goal in enumerate(goals):
        goal = _need(goal, ("position",), f"{where}: goals[{j}]")
        out = {**goal, "position": _vec(goal["position"], 3, f"{where}: goals[{j}].position")}
        if "radius" in goal:
            r = goal["radius"]
            _check(_is_num(r), f"{where}: goals[{j}].radius", "a number (metres)", r)
            out["radius"] = float(r)
        parsed_goals.append(out)
    path = rec["reference_path"]
    ok = isinstance(path, list) and len(path) > 0
    _check(ok, f"{where}: reference_path", "a non-empty list of [x, y, z]", path)
    instr = _need(rec["instruction"], INSTRUCTION_KEYS, f"{where}: instruction")
    text, tokens = instr["instruction_text"], instr["instruction_tokens"]
    _check(isinstance(text, str), f"{where}: instruction.instruction_text", "a string", text)
    ok = isinstance(tokens, list) and all(_is_int(t) and t >= 0 for t in tokens)
    _check(
        ok, f"{where}: instruction.instruction_tokens", "a list of non-negative integers", tokens
    )
    return Episode(
        episode_id=rec["episode_id"],
        trajectory_id=rec["trajectory_id"],
        scene_id=rec["scene_id"],
        start_position=_vec(rec["start_position"], 3, f"{where}: start_position ([x, y, z])"),
        start_rotation=_vec(rec["start_rotation"], 4, f"{where}: start_rotation ([x, y, z, w])"),
        goals=parsed_goals,
        reference_path=[_vec(p, 3, f"{where}: reference_path[{j}]") for j, p in enumerate(path)],
        instruction_text=text,
        instruction_tokens=list(tokens),
        info={**info, "geodesic_distance": float(geo)},
    )


def _parse_gt(rec: object, where: str) -> EpisodeGT:
    """One validated ground-truth record as an EpisodeGT."""
    rec = _need(rec, GT_KEYS, where)
    locs, actions, fwd = rec["locations"], rec["actions"], rec["forward_steps"]
    _check(isinstance(locs, list), f"{where}: locations", "a list of [x, y, z]", locs)
    valid = [int(a) for a in Action]
    ok = isinstance(actions, list) and all(_is_int(a) and a in valid for a in actions)
    _check(ok, f"{where}: actions", f"a list of action ids in {valid}", actions)
    n_fwd = actions.count(int(Action.MOVE_FORWARD))
    _check(
        fwd == n_fwd and _is_int(fwd), f"{where}: forward_steps", f"{n_fwd} (MOVE_FORWARDs)", fwd
    )
    parsed = [_vec(p, 3, f"{where}: locations[{j}]") for j, p in enumerate(locs)]
    return EpisodeGT(locations=parsed, actions=list(actions), forward_steps=fwd)


def _load_json_gz(path: str | os.PathLike) -> object:
    """The JSON content of a gzip file, every failure as EpisodeFileError."""
    if not Path(path).is_file():
        raise EpisodeFileError(f"{path}: no such file (expected a habitat-style .json.gz file)")
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except (gzip.BadGzipFile, EOFError, OSError) as exc:
        msg = f"{path}: not a valid gzip file ({exc}); expected gzipped JSON"
        raise EpisodeFileError(msg) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise EpisodeFileError(f"{path}: invalid JSON inside the gzip ({exc})") from exc


def _dump_json_gz(path: str | os.PathLike, data: object) -> None:
    """Write `data` as gzip-compressed JSON with reproducible bytes (mtime 0, no name)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    payload = json.dumps(data, allow_nan=False).encode("utf-8")
    with open(path, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as f:
        f.write(payload)


def read_episodes(path: str | os.PathLike) -> tuple[list[Episode], InstructionVocab]:
    """Read and validate an R2R-CE episode file: its episodes and its vocabulary."""
    data = _need(_load_json_gz(path), ("episodes", "instruction_vocab"), f"{path} (top level)")
    _check(isinstance(data["episodes"], list), f"{path}: episodes", "a list", data["episodes"])
    try:
        vocab = InstructionVocab.from_dict(data["instruction_vocab"])
    except EpisodeFileError as exc:
        raise EpisodeFileError(f"{path}: {exc}") from None
    episodes = [
        _parse_episode(r, f"{path}: episode index {i}") for i, r in enumerate(data["episodes"])
    ]
    ids = [ep.episode_id for ep in episodes]
    dup = sorted({i for i in ids if ids.count(i) > 1}) if len(set(ids)) < len(ids) else []
    _check(not dup, f"{path}: episodes", "unique episode ids (duplicated ids)", dup)
    return episodes, vocab


def read_gt(path: str | os.PathLike) -> dict[int, EpisodeGT]:
    """Read and validate a `_gt.json.gz` file: episode_id -> EpisodeGT."""
    data = _load_json_gz(path)
    _check(isinstance(data, dict), f"{path} (top level)", "an object {episode_id: ...}", data)
    out: dict[int, EpisodeGT] = {}
    for key, rec in data.items():  # type: ignore[union-attr]
        _check(key.isdigit(), f"{path}: key", "an episode id (digits)", key)
        out[int(key)] = _parse_gt(rec, f"{path}: episode_id {key}")
    return out


def episode_record(episode: Episode, vocab: InstructionVocab) -> dict:
    """The R2R-CE json record of `episode` (keys in the file's order), tokens from `vocab`."""
    tokens = vocab.encode(episode.instruction_text)
    where = f"cannot write episode_id {episode.episode_id}"
    given = list(episode.instruction_tokens)
    _check(not given or given == tokens, f"{where}: instruction_tokens", f"{tokens[:8]}...", given)
    goals = []
    for g in episode.goals:
        goal = {**g, "position": [float(v) for v in g["position"]]}
        if "radius" in g:
            goal["radius"] = float(g["radius"])
        goals.append(goal)
    rec = {
        "episode_id": int(episode.episode_id),
        "trajectory_id": int(episode.trajectory_id),
        "scene_id": episode.scene_id,
        "start_position": [float(v) for v in episode.start_position],
        "start_rotation": [float(v) for v in episode.start_rotation],
        "info": {**episode.info, "geodesic_distance": float(episode.info["geodesic_distance"])},
        "goals": goals,
        "instruction": {"instruction_text": episode.instruction_text, "instruction_tokens": tokens},
        "reference_path": [[float(v) for v in p] for p in episode.reference_path],
    }
    _parse_episode(rec, where)
    return rec


def write_episodes(
    path: str | os.PathLike, episodes: Sequence[Episode], vocab: InstructionVocab
) -> None:
    """Write episodes as an R2R-CE `{split}.json.gz` (tokens encoded with `vocab`)."""
    ids = [ep.episode_id for ep in episodes]
    _check(len(set(ids)) == len(ids), f"cannot write {path}", "unique episode ids", ids)
    records = [episode_record(ep, vocab) for ep in episodes]
    _dump_json_gz(path, {"episodes": records, "instruction_vocab": vocab.to_dict()})


def write_gt(path: str | os.PathLike, gt: Mapping[int, EpisodeGT]) -> None:
    """Write ground truth as an R2R-CE `{split}_gt.json.gz` (keys are str(episode_id))."""
    data = {}
    for eid, g in gt.items():
        rec = {
            "locations": [[float(v) for v in p] for p in g.locations],
            "actions": [int(a) for a in g.actions],
            "forward_steps": int(g.forward_steps),
        }
        _parse_gt(rec, f"cannot write {path}: episode_id {eid}")
        data[str(int(eid))] = rec
    _dump_json_gz(path, data)


def split_paths(directory: str | os.PathLike, split: str) -> tuple[Path, Path]:
    """The episode and ground-truth file paths of `split` in `directory`."""
    return Path(directory) / f"{split}.json.gz", Path(directory) / f"{split}_gt.json.gz"


def write_split(
    out_dir: str | os.PathLike,
    split: str,
    episodes: Sequence[Episode],
    gt: Mapping[int, EpisodeGT],
    vocab: InstructionVocab,
) -> tuple[Path, Path]:
    """Write `{split}.json.gz` and `{split}_gt.json.gz` into out_dir; returns both paths."""
    diff = sorted({ep.episode_id for ep in episodes} ^ set(gt))
    _check(not diff, f"cannot write split {split!r}", "the same ids in episodes and gt", diff)
    ep_path, gt_path = split_paths(out_dir, split)
    write_episodes(ep_path, episodes, vocab)
    write_gt(gt_path, gt)
    return ep_path, gt_path


def read_split(
    directory: str | os.PathLike, split: str
) -> tuple[list[Episode], dict[int, EpisodeGT], InstructionVocab]:
    """Read a split's two files and check that their episode ids match."""
    ep_path, gt_path = split_paths(directory, split)
    episodes, vocab = read_episodes(ep_path)
    gt = read_gt(gt_path)
    diff = sorted({ep.episode_id for ep in episodes} ^ set(gt))
    _check(not diff, f"{ep_path} vs {gt_path}", "the same episode ids (differing ids)", diff)
    return episodes, gt, vocab


def reference_dir() -> Path:
    """The real R2R-CE folder: $MAPDREAM_R2R_REFERENCE_DIR, else ../shared/data/r2r_ce_v1-3."""
    env = os.environ.get(REFERENCE_DIR_ENV)
    return Path(env).expanduser().resolve() if env else DEFAULT_REFERENCE_DIR.resolve()


def reference_split_paths(split: str = "val_unseen") -> tuple[Path, Path]:
    """The real split's episode and gt files, or ReferenceDataNotFoundError naming the env var."""
    paths = split_paths(reference_dir(), split)
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        raise ReferenceDataNotFoundError(
            f"R2R-CE reference files not found: {missing}; set {REFERENCE_DIR_ENV} to the folder "
            f"holding {split}.json.gz and {split}_gt.json.gz (default {DEFAULT_REFERENCE_DIR})"
        )
    return paths
