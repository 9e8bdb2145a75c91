"""`mapdream-trainer data ...`: write, measure and look at the benchmark's episodes."""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path

from tqdm import tqdm

from mapdream.sim.episode import Episode, EpisodeGT
from mapdream.sim.r2r_format import (
    InstructionVocab,
    ReferenceDataNotFoundError,
    read_split,
    reference_split_paths,
    split_paths,
    write_split,
)
from mapdream.sim.reference_stats import SHIPPED_PATH, reference_stats
from mapdream.sim.splits import SplitSpec, get_split, iter_split
from mapdream.sim.stats import compare_stats, split_stats


def generate(spec: SplitSpec) -> tuple[list[Episode], dict[int, EpisodeGT]]:
    """All episodes of a split, with a progress bar on stderr."""
    episodes, gt = [], {}
    total = spec.n_scenes * spec.episodes_per_scene
    bar = tqdm(
        iter_split(spec), total=total, desc=f"episodes {spec.name}", unit="ep", file=sys.stderr
    )
    for episode, truth in bar:
        episodes.append(episode)
        gt[episode.episode_id] = truth
    return episodes, gt


def load_or_generate(
    spec: SplitSpec, data_dir: Path | None
) -> tuple[list[Episode], dict[int, EpisodeGT]]:
    """The split from `data_dir` when its files are there, else freshly generated."""
    if data_dir is not None and split_paths(data_dir, spec.name)[0].exists():
        episodes, gt, _ = read_split(data_dir, spec.name)
        return episodes, gt
    return generate(spec)


def cmd_episodes(spec: SplitSpec, out: Path) -> int:
    """Write `out/SPLIT.json.gz` and `out/SPLIT_gt.json.gz`."""
    episodes, gt = generate(spec)
    vocab = InstructionVocab.from_texts(e.instruction_text for e in episodes)
    paths = write_split(out, spec.name, episodes, gt, vocab)
    print(f"wrote {len(episodes)} episodes over {spec.n_scenes} scenes: {paths[0]} and {paths[1]}")
    return 0


def cmd_stats(spec: SplitSpec, data_dir: Path | None, as_json: bool, check: bool) -> int:
    """Compare the split's statistics with the real R2R-CE val_unseen file.

    Without the reference files (a clone with no ../shared) it prints the split's own
    figures and one line on how to add the reference; `--check` then has nothing to check.
    """
    reference, missing = _reference_stats()
    episodes, gt = load_or_generate(spec, data_dir)
    synthetic = split_stats(episodes, gt)
    failures = []
    if reference is not None and spec.style == "r2r":
        failures = compare_stats(synthetic, reference)
    elif reference is not None:  # RxR-like splits are longer by design: R2R-CE is for scale
        print(
            f"note: {spec.name} is RxR-like; the R2R-CE reference is shown for scale",
            file=sys.stderr,
        )
    if as_json:
        print(json.dumps({"synthetic": synthetic, "reference": reference}))
    else:
        print(_stats_table(synthetic, reference))
    if missing:
        print(f"note: {missing}", file=sys.stderr)
    for failure in failures:
        print(f"mismatch: {failure}", file=sys.stderr)
    return 1 if check and failures else 0


def _reference_stats() -> tuple[dict | None, str]:
    """(the R2R-CE val_unseen statistics, '') from the real files when they are found, else
    (the same numbers shipped with the package, a note on where the real files go)."""
    try:
        reference_split_paths("val_unseen")
    except ReferenceDataNotFoundError as err:
        stats, _ = reference_stats()
        return stats, f"R2R-CE figures from the shipped {SHIPPED_PATH.name}; {err}"
    return reference_stats()[0], ""


def _stats_table(synthetic: dict, reference: dict | None) -> str:
    """Synthetic next to R2R-CE, or the synthetic column alone without the reference."""
    w = 26
    ref = reference or {}
    other = "R2R-CE" if reference is not None else ""

    def cell(value: float | None, fmt: str) -> str:
        return f"{value:>12{fmt}}" if value is not None else ""

    lines = [f"{'statistic':<{w}}{'synthetic':>12}{other:>12}".rstrip()]
    for key in ("geodesic_m", "gt_steps", "instruction_words"):
        theirs = ref[key]["mean"] if ref else None
        lines.append(f"{key + ' (mean)':<22}{synthetic[key]['mean']:>12.2f}{cell(theirs, '.2f')}")
    for name, frac in synthetic["action_mix"].items():
        theirs = 100 * ref["action_mix"][name] if ref else None
        lines.append(f"{name + ' %':<22}{100 * frac:>12.1f}{cell(theirs, '.1f')}")
    lines.append(f"{'episodes':<22}{synthetic['episodes']:>12}{cell(ref.get('episodes'), '')}")
    return "\n".join(lines)


def cmd_render(
    spec: SplitSpec, data_dir: Path | None, episode_id: int, out: Path, size_px: int
) -> int:
    """PNGs of one episode: frames along the expert path, BEV channels, top-down map."""
    from mapdream.sim.bev import BEVSpec
    from mapdream.sim.env import MiniWorldSimulator
    from mapdream.sim.simulator import SimConfig
    from mapdream.sim.visualize import bev_panel, frame_strip, save_rgb, top_down_map

    episodes, gt = _find_episode(spec, data_dir, episode_id)
    episode = next(e for e in episodes if e.episode_id == episode_id)
    truth = gt[episode_id]
    out.mkdir(parents=True, exist_ok=True)
    sim = MiniWorldSimulator(SimConfig(rgb_size_px=size_px), bev_spec=BEVSpec())
    obs = sim.reset(episode)
    frames, bevs = [obs.rgb], [sim.ground_truth_bev()]
    for action in truth.actions:
        if sim.episode_over:
            break
        obs = sim.step(action)
        frames.append(obs.rgb)
        bevs.append(sim.ground_truth_bev())
    picks = sorted({round(i * (len(frames) - 1) / 7) for i in range(8)})
    stem = f"{spec.name}_episode_{episode_id}"
    save_rgb(
        out / f"{stem}_frames.png",
        frame_strip([frames[i] for i in picks], [f"step {i}" for i in picks]),
    )
    bev_picks = picks[:: max(len(picks) // 4, 1)][:4]
    save_rgb(
        out / f"{stem}_bev.png",
        bev_panel([bevs[i] for i in bev_picks], [f"step {i}" for i in bev_picks]),
    )
    top_down_map(out / f"{stem}_topdown.png", sim.scene, episode, truth)
    sim.close()
    print(f"instruction: {episode.instruction_text}")
    for kind in ("frames", "bev", "topdown"):
        print(f"wrote {out / f'{stem}_{kind}.png'}")
    return 0


def first_episodes(
    spec: SplitSpec, data_dir: Path | None, n: int
) -> list[tuple[Episode, EpisodeGT]]:
    """The split's first `n` episodes with their ground truth: read from `data_dir` when the
    split is written there, else generated only as far as needed."""
    if data_dir is not None and split_paths(data_dir, spec.name)[0].exists():
        episodes, gt, _ = read_split(data_dir, spec.name)
        return [(e, gt[e.episode_id]) for e in episodes[:n]]
    return list(itertools.islice(iter_split(spec), n))


def _find_episode(spec: SplitSpec, data_dir: Path | None, episode_id: int):
    """Episodes of the split up to `episode_id` (ids run 1, 2, ... in split order)."""
    pairs = first_episodes(spec, data_dir, max(episode_id, 1))
    episodes = [e for e, _ in pairs]
    gt = {e.episode_id: g for e, g in pairs}
    if episode_id not in gt:
        last = max(gt) if gt else 0
        raise SystemExit(
            f"error: split {spec.name!r} has no episode {episode_id} (ids run 1..{last})"
        )
    return episodes, gt


def resolve_split(name: str, scenes: int | None, per_scene: int | None) -> SplitSpec:
    """The split spec, or a clean CLI error listing the valid names."""
    try:
        return get_split(name, scenes, per_scene)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
