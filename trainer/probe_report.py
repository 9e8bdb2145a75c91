"""The probe's report as markdown: the tables `mapdream-trainer probe` prints and writes
to probe.md, from the JSON report (`probe_figures.analyse`)."""

from __future__ import annotations


def fmt_num(x: float | None, digits: int = 3, signed: bool = False) -> str:
    """A figure for the tables: fixed digits, "-" when missing."""
    if x is None:
        return "-"
    return f"{x:+.{digits}f}" if signed else f"{x:.{digits}f}"


def fmt_pct(x: float | None) -> str:
    """A share for the tables, in percent."""
    return "-" if x is None else f"{100 * x:.1f}%"


def format_markdown(r: dict) -> str:
    """The report as markdown tables."""
    at = f"every {r['every']}th"
    runs = "of its own runs" if r.get("drive") else "oracle replays"
    if r.get("driver"):
        runs = f"runs of {r['driver']}"
    out = [
        f"probe of {r['model_version']} on {r['split']}: {r['states']} states of "
        f"{r['episodes']} {runs} ({at}), {r['wall_s']} s",
        "",
        "| NLL (nats) | as served | instruction swapped | current swapped | history swapped "
        "| no history |",
        "|---|---|---|---|---|---|",
    ]
    variants = ("instruction", "current", "history", "no_history")
    for module, what in (("map", "map module, GT map tokens"), ("policy", "policy, expert chunk")):
        s = r["sensitivity"][module]
        if s is not None:
            cells = [fmt_num(s["delta"][v], signed=True) for v in variants]
            out.append(f"| {what} | {fmt_num(s['nll'])} | " + " | ".join(cells) + " |")
    codes = {"gt": "given the GT map's codes", None: "no map"}[r["policy_map_codes"]]
    out += ["", f"(changes when the input is another episode's or removed; policy {codes})"]
    if r["pixels"] is not None:
        out += [
            "",
            "| map | pixels | share | occupancy acc | distance MAE | landmark IoU |",
            "|---|---|---|---|---|---|",
        ]
        for kind, sets in r["pixels"].items():
            total = sets["observed"]["pixels"] + sets["unobserved"]["pixels"]
            for name, m in sets.items():
                share = m["pixels"] / total if total else None
                out.append(
                    f"| {kind} | {name} | {fmt_pct(share)} | {fmt_pct(m['occupancy_accuracy'])} | "
                    f"{fmt_num(m['distance_mae'])} | {fmt_num(m['landmark_iou'])} |"
                )
        g = r["goal_direction"]
        kinds = list(g["accuracy"])
        out += [
            "",
            f"goal direction within {g['within_deg']:.0f} deg ({g['states']} states, "
            f"{g['skipped']} skipped: no GT direction)",
            "",
            "| " + " | ".join(kinds) + " |",
            "|" + "---|" * len(kinds),
            "| " + " | ".join(fmt_pct(g["accuracy"][k]) for k in kinds) + " |",
        ]
        e = r["instruction_effect"]
        ratio = e["distance_mae_ratio"]
        out += [
            "",
            "another episode's instruction (map generated from it, all else as served): "
            f"distance MAE x{fmt_num(ratio['observed'], 2)} on observed, "
            f"x{fmt_num(ratio['unobserved'], 2)} on unobserved pixels; goal direction "
            f"{fmt_num(e['goal_direction_points'], 1, signed=True)} points",
        ]
        t = r["tokens"]
        out += [
            "",
            "| token accuracy teacher forced | free running | most frequent code | "
            "codes in use | median cos to nearest code |",
            "|---|---|---|---|---|",
            f"| {fmt_pct(t['teacher_forced_accuracy'])} | {fmt_pct(t['free_running_accuracy'])} | "
            f"{fmt_pct(t['most_frequent_code_accuracy'])} | {t['codes_in_use']} of "
            f"{t['codebook_size']} | {fmt_num(t['median_nearest_code_cosine'])} |",
        ]
    o = r["opening_turn"]
    out += [
        "",
        f"instructions that open with a left or right turn ({o['episodes']} episodes), first "
        f"state: the policy turns that way {fmt_pct(o['policy_turns_that_way'])}, the generated "
        f"map puts the goal on that side {fmt_pct(o['map_goal_on_that_side'])} (the expert "
        f"turns that way {fmt_pct(o['expert_turns_that_way'])})",
    ]
    a = r["first_action_agreement"]
    out += [
        "",
        "| first-action agreement | " + " | ".join(a) + " |",
        "|---|" + "---|" * len(a),
        "| with the expert | " + " | ".join(fmt_num(v) for v in a.values()) + " |",
    ]
    g = r.get("stop_gate")
    if g is not None:
        out += [
            "",
            f"stop gate (threshold {g['threshold']}; within reach: {g['near']} of {g['states']} "
            f"states; the policy's own STOPs: {g['policy_stops']}, {g['policy_stops_near']} of "
            "them within reach)",
            "",
            "| states | AUC | far vetoed | near let through |",
            "|---|---|---|---|",
        ]
        for name, key in (("all", "all"), ("where the policy would STOP", "at_policy_stops")):
            v = g[key] or {}
            out.append(
                f"| {name} | {fmt_num(v.get('auc'))} | {fmt_pct(v.get('far_vetoed'))} | "
                f"{fmt_pct(v.get('near_allowed'))} |"
            )
    h = r.get("goal_head")
    if h is not None:
        acc = h["accuracy"]
        out += [
            "",
            f"goal head on the map module's BOS state ({h['states']} states): goal within 45 "
            f"deg {fmt_pct(acc['as_served'])} as served, {fmt_pct(acc['instruction_swapped'])} "
            f"with another episode's instruction "
            f"({fmt_num(h['instruction_swapped_points'], 1, signed=True)} points); on an opening "
            f"turn's side {fmt_pct(h['opening_turn_on_that_side'])} of "
            f"{h['opening_turn_episodes']} episodes",
        ]
    out += [f"\nskipped: {s}" for s in r["skipped"]]
    return "\n".join(out)
