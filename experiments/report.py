"""Render the paper's tables (and a learning-curve plot) from run folders' results.json files alone.

    python -m experiments.report runs/A runs/B ... [--out docs/RESULTS.md] [--plot docs/curves.png]
                                                  [--title TEXT] [--notes FILE.md]
                                                  [--paired runs/A,runs/C runs/B,runs/D ...]

Tables: the runs (method, tasks, seeds, preset, env steps, wall time); after-training success per task and
method (R[i][i], mean over seeds); A / FT / BWT+ / REM as mean +- SEM over seeds, next to the paper's
numbers (docs/REFERENCE.md, section 5, mean over 3 seeds); the new-agent-per-task methods under both readings of R; the
paper's findings checked; where our six-task runs and the paper's table part; the R matrices.
``--notes`` appends a hand-written markdown file (the why behind the numbers) after the generated tables.
``--paired LEFT RIGHT`` adds two configurations' per-seed differences on the seeds they share.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from hnppo_jax.methods import FRESH_PER_TASK
from hnppo_jax.metrics import aggregate_metrics, cl_metrics, own_agent_matrix

# The seed paper's Table (docs/REFERENCE.md, section 5): mean over 3 seeds; None where the paper gives no number.
PAPER = {
    "ppo": {"after": 0.71, "accuracy": 0.24, "forward_transfer": 0.10, "bwt_plus": 0.00, "remembering": 0.29,
            "per_task": [1.00, 1.00, 0.32, 0.32, 0.96, 0.63]},
    "ppo-finetune": {"after": 0.46, "accuracy": 0.20, "forward_transfer": 0.10, "bwt_plus": 0.00,
                     "remembering": 0.47},
    "hnppo-fresh": {"after": 0.63, "accuracy": 0.21, "forward_transfer": 0.03, "bwt_plus": 0.00,
                    "remembering": 0.32},
    "hnppo": {"after": 0.69, "accuracy": 0.81, "forward_transfer": 0.052, "bwt_plus": 0.0015, "remembering": 1.00,
              "per_task": [0.98, 1.00, 0.92, 0.31, 0.59, 0.36]},
    "hnppo-fc": {"after": 0.55, "accuracy": 0.73, "forward_transfer": 0.04, "bwt_plus": 0.00, "remembering": 1.00},
    "hnppo-fc-beta0": {"accuracy": 0.24, "forward_transfer": 0.03, "bwt_plus": 0.00, "remembering": 0.24},
}
METRIC_KEYS = ("accuracy", "forward_transfer", "bwt_plus", "remembering")
METRIC_NAMES = {"accuracy": "A", "forward_transfer": "FT", "bwt_plus": "BWT+", "remembering": "REM"}


def load_run(folder: Path) -> dict:
    path = folder / "results.json"
    if not path.is_file():
        raise SystemExit(f"report: {path} not found")
    try:
        r = json.loads(path.read_text())
    except ValueError as exc:
        raise SystemExit(f"report: {path} is not valid JSON ({exc})")
    for key in ("method", "tasks", "seeds", "accuracy_matrix", "env_steps", "wall_time_s"):
        if key not in r:
            raise SystemExit(f"report: {path} has no {key!r}")
    r["label"] = run_label(r)
    r["folder"] = str(folder)  # where the tables say the run came from
    # Recompute the metrics from the matrices, so the tables never trust a stale summary.
    r["metrics"] = aggregate_metrics([cl_metrics(m) for m in r["accuracy_matrix"]])
    # The new-agent methods' other reading: each earlier task scored with its own agent (derived exactly
    # from a "current" matrix; an "own" study recorded it directly).
    if r["label"] in FRESH_PER_TASK:
        own = r.get("per_task_eval", "current") == "own"
        r["own_metrics"] = r["metrics"] if own else aggregate_metrics(
            [cl_metrics(own_agent_matrix(m)) for m in r["accuracy_matrix"]])
        r["current_metrics"] = None if own else r["metrics"]
    return r


def run_label(r: dict) -> str:
    """The row a run speaks for: its method, marked where its network or penalty is not its method's usual
    one, so that two such runs sit side by side in a table instead of one replacing the other."""
    hn = (r.get("config") or {}).get("hnppo", {})
    if r["method"] == "hnppo-fc" and hn.get("beta") == 0.0:
        return "hnppo-fc-beta0"
    label = r["method"]
    if r["method"].startswith("hnppo") and hn.get("base_vector"):
        label += "+base"  # the chunked network with its base vector (compact-base)
    if r["method"].startswith("hnppo") and hn.get("own_log_std"):
        label += "+own-std"  # the task's own log std in place of the generated one (H11)
    if r["method"].startswith("hnppo") and hn.get("task_heads"):
        label += "+heads"  # a stored mean layer per task, the trunk generated (H15)
    if r["method"].startswith("hnppo") and hn.get("chunk_size") and "beta" in hn:  # a compact network
        from experiments.presets import PRESETS

        preset = PRESETS.get(r.get("preset"))
        if preset is not None and preset.hnppo_beta is not None and hn["beta"] != preset.hnppo_beta:
            label += f" (beta {hn['beta']:g})"  # another penalty strength than its preset's (H10)
        if hn.get("task_start") == "drawn" and run_protocol(r) != "paper":
            label += " (drawn start)"  # a new embedding at every task under restarts, not the previous one (H12)
        elif hn.get("task_start") == "embedding-gated":
            label += " (gated start)"  # the previous embedding where it transfers, else a drawn one (H13)
    return label


def optimizer_summary(r: dict) -> str:
    """The settings that differ most between runs: agent optimizer, clip, beta, epochs x minibatches."""
    cfg = r.get("config") or {}
    shape = f"{cfg.get('epochs', '?')}x{cfg.get('minibatches', '?')}"
    if r["method"].startswith("hnppo"):
        h = cfg.get("hnppo", {})
        extra = "".join(f", {name} {h[key]}" for key, name in (("head_lr", "head lr"), ("critic_lr", "critic lr"))
                        if h.get(key) is not None and (key != "critic_lr" or r["method"] == "hnppo-fc"))
        rule = h.get("update_rule", "paper")
        init = (h.get("hnet_init", "torch") + (" (base vector)" if h.get("base_vector") else "")
                + (", own log std" if h.get("own_log_std") else "")
                + (", task heads" if h.get("task_heads") else ""))
        where = "on the generated network, head solved" if rule == "output" else "on theta"
        return (f"{rule} rule, {init} init: {h.get('adam_flavor', '?')} Adam lr {h.get('lr')} {where}{extra}, "
                f"clip {h.get('max_grad_norm')}, beta {h.get('beta')}, ent {h.get('loss', {}).get('ent_coef')}, "
                f"{shape}")
    pc = cfg.get("ppo", {})
    loss = pc.get("loss", {})
    return (f"Adam lr {pc.get('lr')}, clip {pc.get('max_grad_norm')}, ratio clip {loss.get('clip_eps')}, "
            f"ent {loss.get('ent_coef')}, {shape}")


def _seed_mean(values):
    """Element-wise mean over the seed axis (the first) of nested lists."""
    return [_seed_mean(list(v)) if isinstance(v[0], list) else sum(v) / len(v) for v in zip(*values)] if values else []


def _last_mean(values) -> float:
    mean = _seed_mean(values)
    return mean[-1] if mean else float("nan")


def _steps_to(curve: dict, level: float) -> str:
    for steps, v in zip(curve["env_steps"], _seed_mean(curve["success"])):
        if v >= level:
            return f"{steps:,}"
    return "-"


def steps_to_level(curve: dict, level: float = 0.9) -> list:
    """Per seed: policy steps into the task at its first evaluation with success >= ``level`` (None: never)."""
    out = []
    for seed_curve in curve["success"]:
        hit = next((s for s, v in zip(curve["env_steps"], seed_curve) if v >= level), None)
        out.append(hit)
    return out


def pace_table(runs: list[dict], level: float = 0.9) -> list[str]:
    """Per task: steps to ``level`` of every study (mean +- SEM over the seeds that got there, and how many
    did), and each one's ratio to the first plain-PPO run (``ppo``, a fresh agent per task), shown where
    every seed of both got there."""
    import numpy as np

    base = next((r for r in runs if r["label"] == "ppo"), None)
    # the studies (two or more tasks) beside the baseline; single-task tuning runs stay in the curve table
    runs = [r for r in runs if r is base or len(r["tasks"]) > 1] or runs
    tasks = sorted({c["task"] for r in runs for c in r.get("curves", [])})
    if not tasks:
        return []

    def per_task(r):
        return {c["task"]: steps_to_level(c, level) for c in r.get("curves", [])}

    table = {r["folder"]: per_task(r) for r in runs}

    def cell(hits):
        got = [h for h in hits if h is not None]
        if not got:
            return f"- (0/{len(hits)})", None
        mean = float(np.mean(got))
        sem = float(np.std(got) / np.sqrt(len(got)))
        return f"{mean / 1e6:.2f}M +- {sem / 1e6:.2f}M ({len(got)}/{len(hits)})", mean

    lines = ["", f"## Steps to {level} per task (millions of policy steps into the task; mean +- SEM over the "
             f"seeds that reached it, and how many did)", ""]
    others = [r for r in runs if r is not base]
    head = ["task"] + ([f"ppo `{base['folder']}`"] if base else []) + [f"{r['label']} `{r['folder']}`" for r in others]
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for t in tasks:
        row = [str(t)]
        base_mean = None
        if base:
            text, base_mean = cell(table[base["folder"]].get(t, [])) if t in table[base["folder"]] else ("", None)
            row.append(text)
        for r in others:
            if t not in table[r["folder"]]:
                row.append("")
                continue
            text, mean = cell(table[r["folder"]][t])
            if base_mean and mean and all(h is not None for h in table[r["folder"]][t]):
                text += f", {mean / base_mean:.2f}x ppo"
            row.append(text)
        lines.append("| " + " | ".join(row) + " |")
    return lines


# The paper's qualitative findings (docs/REFERENCE.md, section 5), each checked on every run of the methods it names.
# (claim, label, metric, test on our mean, the paper's figure it rests on, which reading of R: "metrics" as
# recorded, "own_metrics" each earlier task scored with its own agent, "current_metrics" with the current one)
FINDINGS = (
    ("HN-PPO remembers: REM >= 0.99", "hnppo", "remembering", lambda v, ref: v >= 0.99, "REM 1.00", "metrics"),
    ("HN-PPO+fc remembers: REM >= 0.99", "hnppo-fc", "remembering", lambda v, ref: v >= 0.99, "REM 1.00",
     "metrics"),
    ("without the regularizer (beta = 0) HN-PPO+fc forgets: REM at least 0.1 below HN-PPO+fc's", "hnppo-fc-beta0",
     "remembering", lambda v, ref: ref is not None and v <= ref - 0.1, "REM 0.24 against 1.00", "metrics"),
    ("fine-tuning forgets: REM < 0.99", "ppo-finetune", "remembering", lambda v, ref: v < 0.99, "REM 0.47",
     "metrics"),
    ("a fresh hypernetwork per task transfers nothing: FT <= 0.05", "hnppo-fresh", "forward_transfer",
     lambda v, ref: v <= 0.05, "FT 0.03", "metrics"),
    ("a fresh hypernetwork per task cannot forget, each task scored with its own agent: REM >= 0.99",
     "hnppo-fresh", "remembering", lambda v, ref: v >= 0.99, "(by construction)", "own_metrics"),
    ("... but scored with the current agent (the paper's reading) it loses the earlier tasks: REM < 0.99",
     "hnppo-fresh", "remembering", lambda v, ref: v < 0.99, "REM 0.32", "current_metrics"),
)


def findings_table(runs: list[dict]) -> list[str]:
    """The paper's qualitative findings, one row per claim and run of six tasks (``FINDINGS``): our mean
    +- SEM, whether the claim holds on it, and the paper's figure; a claim with no such run says so."""
    six = [r for r in runs if len(r["tasks"]) == 6]
    lines = ["", "## The paper's findings, checked (runs of all six tasks)", "",
             "| claim | run | ours (mean +- SEM) | holds | paper |", "|---|---|---|---|---|"]
    for claim, label, key, test, paper, reading in FINDINGS:
        mine = [r for r in six if r["label"] == label and r.get(reading) is not None]
        if not mine:
            lines.append(f"| {claim} | not run | | | {paper} |")
            continue
        for r in mine:
            mean, sem = r[reading]["mean"][key], r[reading]["sem"][key]
            n = len(r["seeds"])
            where = f"`{r['folder']}` ({n} seed{'s' if n != 1 else ''})"
            ref = None
            if label == "hnppo-fc-beta0":  # against the HN-PPO+fc run of the same preset with the most seeds
                ref_run = max((q for q in six if q["label"] == "hnppo-fc" and q.get("preset") == r.get("preset")),
                              key=lambda q: len(q["seeds"]), default=None)
                if ref_run is None:
                    lines.append(f"| {claim} | {where} | {mean:.3f} +- {sem:.3f} | no HN-PPO+fc run to compare | "
                                 f"{paper} |")
                    continue
                ref = ref_run["metrics"]["mean"][key]
                where += f" against `{ref_run['folder']}` ({ref:.3f})"
            holds = "yes" if test(mean, ref) else "no"
            lines.append(f"| {claim} | {where} | {mean:.3f} +- {sem:.3f} | {holds} | {paper} |")
    return lines


def readings_table(runs: list[dict]) -> list[str]:
    """The new-agent-per-task methods (a fresh agent at every task) under both readings of R: every task
    scored with the current agent (the paper's, and the study's default), and each earlier task scored with
    the agent trained on it (``own_agent_matrix``: such a method then cannot forget)."""
    fresh = [r for r in runs if r.get("own_metrics") is not None and len(r["tasks"]) > 1]
    if not fresh:
        return []
    lines = ["", "## New-agent-per-task methods under both readings of R (mean +- SEM over seeds)", "",
             "R[i][j] for j < i is task j's success after training task i. A method with a new agent per task "
             "has two readings of it: the current agent (trained on task i, the paper's reading) or the agent "
             "trained on task j (derived exactly from R's diagonal: evaluation is deterministic).", "",
             "| run | reading | " + " | ".join(METRIC_NAMES[k] for k in METRIC_KEYS) + " |",
             "|---|---|" + "---|" * len(METRIC_KEYS)]
    for r in fresh:
        for name, reading in (("current agent", "current_metrics"), ("own agent", "own_metrics")):
            m = r.get(reading)
            if m is None:
                continue
            cells = [f"{m['mean'][k]:.3f} +- {m['sem'][k]:.3f}" for k in METRIC_KEYS]
            lines.append(f"| {r['label']} `{r['folder']}` | {name} | " + " | ".join(cells) + " |")
    return lines


def _after_training(r: dict) -> tuple[float, float]:
    """Mean +- SEM over seeds of the after-training success averaged over tasks (mean of R's diagonal)."""
    import numpy as np

    per_seed = [float(np.mean(np.diag(np.asarray(m, np.float64)))) for m in r["accuracy_matrix"]]
    return float(np.mean(per_seed)), float(np.std(per_seed) / np.sqrt(len(per_seed)))


def six_task_run_per_method(runs: list[dict]) -> dict[str, dict]:
    """Per method label, the run of all six tasks that speaks for it: the one with the most seeds (the first
    listed among equals)."""
    best = {}
    for r in runs:
        if len(r["tasks"]) == 6 and (r["label"] not in best or len(r["seeds"]) > len(best[r["label"]]["seeds"])):
            best[r["label"]] = r
    return best


def paper_gap_table(runs: list[dict], tolerance: float = 0.05) -> list[str]:
    """Ours against the paper's table, per method (its six-task run with the most seeds) and figure: ours
    "agrees" where the paper's mean lies within max(2 SEM, ``tolerance``) of ours, else it is "higher" or
    "lower" than the paper's."""
    best = {label: r for label, r in six_task_run_per_method(runs).items() if label in PAPER}
    if not best:
        return []
    lines = ["", f"## Ours against the paper's table (six-task runs; \"agrees\": the paper's mean within "
             f"max(2 SEM, {tolerance}) of ours)", "",
             "| method | run | figure | ours (mean +- SEM) | paper | ours - paper | verdict |",
             "|---|---|---|---|---|---|---|"]
    for label, r in best.items():
        paper = PAPER[label]
        figures = [("after-training success, avg of 6", "after", _after_training(r))]
        figures += [(METRIC_NAMES[k], k, (r["metrics"]["mean"][k], r["metrics"]["sem"][k])) for k in METRIC_KEYS]
        for name, key, (mean, sem) in figures:
            if key not in paper:
                continue
            ref = paper[key]
            gap = mean - ref
            verdict = "agrees" if abs(gap) <= max(2 * sem, tolerance) else ("higher" if gap > 0 else "lower")
            lines.append(f"| {label} | `{r['folder']}` | {name} | {mean:.3f} +- {sem:.3f} | {_paper_figure(ref)} | "
                         f"{gap:+.3f} | {verdict} |")
    return lines


def _paper_figure(x: float) -> str:
    """The paper's figure as it prints it: two decimals, or its own digits where it gives more (0.052)."""
    return f"{x:.2f}" if round(x, 2) == x else f"{x}"


def wall_time_line(runs: list[dict]) -> list[str]:
    """The six-task studies' wall time, summed over one run per method (the most seeds)."""
    best = six_task_run_per_method(runs)
    if len(best) < 2:
        return []
    total = sum(r["wall_time_s"] for r in best.values())
    parts = ", ".join(f"{label} {r['wall_time_s'] / 60:.1f}" for label, r in best.items())
    return ["", f"The six-task studies above, one per method, took **{total / 60:.1f} min** of wall time in all "
            f"({parts} min; each study's results.json `wall_time_s`)."]


def run_protocol(r: dict) -> str:
    """The task protocol a run ran (its config's, named by today's registry where it was recorded as
    ``custom``; for a record from before the protocol was one object, the one
    :func:`hnppo_jax.protocol.from_legacy` names)."""
    cfg = r.get("config") or {}
    if isinstance(cfg.get("protocol"), dict):
        if cfg["protocol"].get("name", "custom") != "custom" or "method" not in cfg:
            return cfg["protocol"].get("name", "custom")
        from hnppo_jax.protocol import protocol_from_dict

        try:  # a custom one that a later entry names exactly (protocol_from_dict)
            return protocol_from_dict(cfg["protocol"], cfg["method"]).name
        except (TypeError, ValueError):  # not a protocol this version can build
            return "custom"
    if not cfg:
        return "?"
    from hnppo_jax.protocol import from_legacy

    return from_legacy(cfg)["protocol"]["name"]


def _group(r: dict) -> tuple[str, str]:
    from experiments.seeds import seed_group

    return run_protocol(r), seed_group(r["seeds"])


def _interval(r: dict, key: str, reading: str = "metrics") -> dict:
    from hnppo_jax.metrics import interval_estimates

    return interval_estimates([d[key] for d in r[reading]["per_seed"]])


def _iqm_cell(est: dict) -> str:
    return f"{est['iqm']:.3f} [{est['low']:.3f}, {est['high']:.3f}]"


def protocol_tables(runs: list[dict]) -> list[str]:
    """The six-task runs by (protocol, seed group): per method, A and REM as the interquartile mean with its
    95% stratified-bootstrap interval (rliable) and as mean +- SEM, the after-training success, and what
    the method keeps after training. One table per group, the groups side by side in one overview."""
    from hnppo_jax.footprint import exact_text, growth_text, human_bytes, kept_after_training

    six = [r for r in runs if len(r["tasks"]) == 6]
    if not six:
        return []
    groups: dict[tuple[str, str], dict[str, dict]] = {}
    for r in six:
        g = groups.setdefault(_group(r), {})
        if r["label"] not in g or len(r["seeds"]) > len(g[r["label"]]["seeds"]):
            g[r["label"]] = r
    order = sorted(groups, key=lambda g: ({"paper": 0, "adaptive": 1}.get(g[0], 2), {"tuning": 0, "held-out": 1}
                                          .get(g[1], 2)))
    labels = [m for m in ("ppo", "ppo-finetune", "ppo-stored", "hnppo-fresh", "hnppo", "hnppo-fc", "hnppo-fc-beta0")
              if any(m in groups[g] for g in order)]
    labels += sorted({r["label"] for g in order for r in groups[g].values()} - set(labels))
    lines = ["", "## One protocol for every method: A and REM by protocol and seeds", "",
             "Each cell: the interquartile mean over seeds with its 95% stratified-bootstrap interval (rliable; "
             "with three seeds the IQM is the mean, and the interval spans the seeds' spread). Tuning seeds "
             "are those every tuning run used; held-out seeds were used by none.", "",
             "| method | " + " | ".join(f"{p}, {s} seeds: A | REM" for p, s in order) + " |",
             "|---|" + "---|---|" * len(order)]
    for m in labels:
        cells = []
        for g in order:
            r = groups[g].get(m)
            cells += ([_iqm_cell(_interval(r, "accuracy")), _iqm_cell(_interval(r, "remembering"))] if r else ["", ""])
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    for p, sg in order:
        lines += ["", f"### Protocol `{p}`, {sg} seeds", "",
                  "| method | run | seeds | A: IQM [95% CI] | A: mean +- SEM | REM: IQM [95% CI] | REM: mean +- SEM | "
                  "after-training success | kept after training (N = 6) | growth | exact for | compression |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m in labels:
            r = groups[(p, sg)].get(m)
            if r is None:
                continue
            a, rem = _interval(r, "accuracy"), _interval(r, "remembering")
            after, after_sem = _after_training(r)
            kept = kept_after_training(r["config"], 6) if r.get("config") else None
            mem = (f"{kept['numbers']:,} ({human_bytes(kept['bytes'])})", growth_text(kept["per_task"]),
                   exact_text(kept["exact_up_to"]), f"{kept['compression_ratio']:.3g}") if kept else ("", "", "", "")
            lines.append(f"| {m} | `{r['folder']}` | {','.join(map(str, r['seeds']))} | {_iqm_cell(a)} | "
                         f"{a['mean']:.3f} +- {a['sem']:.3f} | {_iqm_cell(rem)} | {rem['mean']:.3f} +- {rem['sem']:.3f} | "
                         f"{after:.3f} +- {after_sem:.3f} | {mem[0]} | {mem[1]} | {mem[2]} | {mem[3]} |")
    return lines


def configuration_key(r: dict) -> tuple:
    """What makes two runs one configuration: method and config, the config read through the current
    dataclasses (:func:`hnppo_jax.study.study_identity`), so that a run recorded before a field existed
    pools with a run that has the field at its default. Not the preset's name: the recorded config is all
    that a preset sets, so a run made with flags and one made with the preset that names them are one
    configuration (the paper-full preset's two held-out rows). The label and the protocol follow from these
    (run_label, run_protocol), so runs of one key share them too."""
    from hnppo_jax.study import study_identity

    config = study_identity({"method": r["method"], "config": r.get("config") or {}})["config"]
    return r["method"], json.dumps(config, sort_keys=True)


def _seed_readings(runs: list[dict]) -> list[tuple[int, dict]]:
    """``(seed, that seed's metrics)`` over the runs, in seed order: the bootstrap's draws index the values,
    so an interval would otherwise depend on the order the folders were named in."""
    return sorted((s, d) for r in runs for s, d in zip(r["seeds"], r["metrics"]["per_seed"]))


def pooled_held_out(runs: list[dict]) -> list[dict]:
    """Runs of one configuration on several held-out seed sets, pooled: where two or more six-task runs
    share method, preset, config and protocol, use no tuning seed and have disjoint seeds, their per-seed
    readings are one sample. A hypothesis chosen on one held-out set is then read on every set together
    (docs/DECISIONS.md, "H12 replicated"), not on the set that happened to look best. Returns, per pooled
    group, ``{"label", "protocol", "folders", "seeds", "accuracy", "remembering"}`` (interval estimates)."""
    from experiments.seeds import TUNING_SEEDS
    from hnppo_jax.metrics import interval_estimates

    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        if len(r["tasks"]) == 6 and not set(r["seeds"]) & set(TUNING_SEEDS):
            groups.setdefault(configuration_key(r), []).append(r)
    pooled = []
    for members in groups.values():
        seeds = [s for r in members for s in r["seeds"]]
        if len(members) < 2 or len(set(seeds)) != len(seeds):
            continue  # one set, or overlapping sets (a rerun, not a second sample)
        by_seed = _seed_readings(members)
        seeds, per_seed = [s for s, _ in by_seed], [d for _, d in by_seed]
        pooled.append({"label": members[0]["label"], "protocol": run_protocol(members[0]),
                       "folders": [r["folder"] for r in members], "seeds": seeds,
                       "accuracy": interval_estimates([d["accuracy"] for d in per_seed]),
                       "remembering": interval_estimates([d["remembering"] for d in per_seed])})
    return pooled


def pooled_table(runs: list[dict]) -> list[str]:
    """The pooled rows of :func:`pooled_held_out` as a table (nothing where no configuration ran on two
    held-out sets)."""
    pooled = pooled_held_out(runs)
    if not pooled:
        return []
    lines = ["", "## One configuration on every held-out seed set, pooled", "",
             "Runs of the same configuration (method, preset, config, protocol) on disjoint held-out seed sets, "
             "read as one sample of their seeds together.", "",
             "| method | protocol | runs | seeds | A: IQM [95% CI] | A: mean +- SEM | REM: IQM [95% CI] | "
             "REM: mean +- SEM |", "|---|---|---|---|---|---|---|---|"]
    for p in pooled:
        a, rem = p["accuracy"], p["remembering"]
        lines.append(f"| {p['label']} | {p['protocol']} | {', '.join(f'`{f}`' for f in p['folders'])} | "
                     f"{','.join(map(str, p['seeds']))} | {_iqm_cell(a)} | {a['mean']:.3f} +- {a['sem']:.3f} | "
                     f"{_iqm_cell(rem)} | {rem['mean']:.3f} +- {rem['sem']:.3f} |")
    return lines


def paired_side(runs: list[dict]) -> dict:
    """One side of a paired comparison: the six-task runs of one configuration (the pooling key of
    :func:`pooled_held_out`) on disjoint seeds, as ``{"label", "folders", "accuracy": {seed: A},
    "remembering": {seed: REM}}``. Raises ValueError on a side that mixes configurations, shorter studies or
    repeats a seed, since its per-seed values would then not be one configuration's."""
    if not runs:
        raise ValueError("a paired side needs at least one run folder")
    if len({configuration_key(r) for r in runs}) > 1:
        raise ValueError("a paired side pools runs of one configuration only; "
                         f"{', '.join(r['folder'] for r in runs)} differ in method, preset or config")
    short = [r["folder"] for r in runs if len(r["tasks"]) != 6]
    if short:
        raise ValueError(f"a paired side reads six-task studies only; {', '.join(short)} ran other tasks")
    seeds = [s for r in runs for s in r["seeds"]]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"a paired side's runs repeat a seed ({seeds}); a rerun is not a second sample")
    per_seed = _seed_readings(runs)
    return {"label": runs[0]["label"], "protocol": run_protocol(runs[0]), "folders": [r["folder"] for r in runs],
            "accuracy": {s: d["accuracy"] for s, d in per_seed},
            "remembering": {s: d["remembering"] for s, d in per_seed}}


def paired_row(left_runs: list[dict], right_runs: list[dict]) -> str:
    """One row of :func:`paired_table`: the per-seed differences (left - right) of A and REM between two
    configurations on the same seeds, each an IQM with its 95% bootstrap interval
    (:func:`hnppo_jax.metrics.paired_difference`), and each side's own A on those seeds. The row says one
    side is ahead only where the interval of A's difference excludes 0. ValueError on sides that cannot be
    paired (:func:`paired_side`, :func:`hnppo_jax.metrics.paired_difference`)."""
    from hnppo_jax.metrics import interval_estimates, paired_difference

    left, right = paired_side(left_runs), paired_side(right_runs)
    a = paired_difference(left["accuracy"], right["accuracy"])
    rem = paired_difference(left["remembering"], right["remembering"])
    # Two sides may differ in their protocol alone (H18): each names its own.
    name = lambda s: f"{s['label']}, {s['protocol']}"  # noqa: E731
    reading = (f"{name(left) if a['low'] > 0 else name(right)} ahead" if a["separated"]
               else f"not separated at {a['n']} seeds")
    side = lambda s: f"{name(s)} (" + ", ".join(f"`{f}`" for f in s["folders"]) + ")"  # noqa: E731
    on_seeds = lambda s: _iqm_cell(interval_estimates([s["accuracy"][k] for k in a["seeds"]]))  # noqa: E731
    return (f"| {side(left)} | {side(right)} | {','.join(map(str, a['seeds']))} | {on_seeds(left)} | "
            f"{on_seeds(right)} | " + " / ".join(f"{d:+.3f}" for d in a["differences"])
            + f" | {a['iqm']:+.3f} [{a['low']:+.3f}, {a['high']:+.3f}] | "
            f"{rem['iqm']:+.3f} [{rem['low']:+.3f}, {rem['high']:+.3f}] | {reading} |")


def paired_table(rows: list[str]) -> list[str]:
    """The rows of :func:`paired_row` under their heading (nothing where no pair was asked for)."""
    if not rows:
        return []
    return ["", "## Paired differences on shared seeds", "",
            "Each row: two configurations on the same seeds, the difference left - right per seed, and its "
            "IQM with the 95% bootstrap interval. A side is ahead only where A's interval excludes 0; "
            "otherwise the two are not separated at that many seeds.", "",
            "| left | right | seeds | left A: IQM [95% CI] | right A: IQM [95% CI] | A: left - right per seed | "
            "A difference: IQM [95% CI] | REM difference: IQM [95% CI] | reading |",
            "|---|---|---|---|---|---|---|---|---|", *rows]


def hypernetwork_over_storage(runs: list[dict], level: float = 0.9) -> list[str]:
    """What each HN method adds over the stored-network reference (ppo-stored) run under the same protocol
    on the same seeds: A, REM, policy steps to ``level`` per task (mean over the seeds that reached it) and
    the numbers kept after training."""
    import numpy as np

    from hnppo_jax.footprint import human_bytes, kept_after_training

    six = [r for r in runs if len(r["tasks"]) == 6]
    refs = [r for r in six if r["label"] == "ppo-stored"]
    rows = []
    for ref in refs:
        for r in six:
            if r["label"] in ("hnppo", "hnppo-fc") and _group(r) == _group(ref) and r["seeds"] == ref["seeds"]:
                rows.append((r, ref))
    if not rows:
        return []
    lines = ["", "## What the hypernetwork adds over a stored network per task", "",
             "Each HN method against `ppo-stored` (fine-tuning that keeps each task's network and scores each task "
             "with it) under the same protocol on the same seeds. Steps: millions of policy steps into each task "
             f"to an evaluation success >= {level}, mean over the seeds that reached it (how many did).", "",
             "| method | against | protocol, seeds | A (HN - stored) | REM (HN - stored) | steps to "
             f"{level} per task, HN | same, stored | kept after training, HN / stored |", "|---|---|---|---|---|---|---|---|"]

    def steps(r):
        out = []
        for c in r["curves"]:
            hits = [h for h in steps_to_level(c, level) if h is not None]
            out.append(f"{np.mean(hits) / 1e6:.2f} ({len(hits)}/{len(c['success'])})" if hits else
                       f"- (0/{len(c['success'])})")
        return " / ".join(out)

    for r, ref in rows:
        a, b = r["metrics"]["mean"], ref["metrics"]["mean"]
        ka, kb = kept_after_training(r["config"], 6), kept_after_training(ref["config"], 6)
        p, sg = _group(r)
        lines.append(f"| {r['label']} `{r['folder']}` | `{ref['folder']}` | {p}, {sg} | "
                     f"{a['accuracy']:.3f} - {b['accuracy']:.3f} = {a['accuracy'] - b['accuracy']:+.3f} | "
                     f"{a['remembering']:.3f} - {b['remembering']:.3f} = {a['remembering'] - b['remembering']:+.3f} | "
                     f"{steps(r)} | {steps(ref)} | {human_bytes(ka['bytes'])} / {human_bytes(kb['bytes'])} "
                     f"({ka['numbers'] / kb['numbers']:.0f}x) |")
    return lines


def _fmt(x, digits=2):
    return "" if x is None else f"{x:.{digits}f}"


def render(runs: list[dict], title: str = "Results", notes: str | None = None, command: str | None = None,
           images: list[tuple[str, str]] | None = None, paired_rows: list[str] | None = None) -> str:
    """The page. ``images``: ``(caption, relative path)`` pairs embedded after the run list;
    ``paired_rows``: the rows of :func:`paired_row` for the paired table."""
    from experiments.seeds import seed_group

    command = command or "python -m experiments.report " + " ".join(r["folder"] for r in runs)
    lines = [f"# {title}", "", f"Generated by `{command}` from the runs' results.json files.", "", "## Runs", "",
             "| run | method | protocol | tasks | seeds | preset | optimizer | env steps (per seed) | wall time |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| `{r['folder']}` | {r['label']} | {run_protocol(r)} | {','.join(map(str, r['tasks']))} | "
                     f"{','.join(map(str, r['seeds']))} ({seed_group(r['seeds'])}) | {r.get('preset', '')} | "
                     f"{optimizer_summary(r)} | {r['env_steps']:,} | {r['wall_time_s'] / 60:.1f} min |")
    lines += protocol_tables(runs)
    lines += pooled_table(runs)
    lines += paired_table(paired_rows or [])
    lines += hypernetwork_over_storage(runs)
    for caption, path in images or []:
        lines += ["", f"![{caption}]({path})"]
    lines += ["", "## Learning curves (current task, mean over seeds)", "",
              "Policy steps into the task at the first evaluation with success >= 0.9 (\"-\": never), and the "
              "task's last evaluation and training figures.", "",
              "| run | task | steps to 0.9 | final eval success | final train success | final train reward |",
              "|---|---|---|---|---|---|"]
    for r in runs:
        for c in r.get("curves", []):
            lines.append(f"| {r['label']} `{r['folder']}` | {c['task']} | {_steps_to(c, 0.9)} | "
                         f"{_last_mean(c.get('success')):.2f} | {_last_mean(c.get('train_success')):.3f} | "
                         f"{_last_mean(c.get('reward')):.2f} |")
    lines += pace_table(runs)
    all_tasks = sorted({t for r in runs for t in r["tasks"]})
    lines += ["", "## After-training success per task (R[i][i], mean over seeds; paper in parentheses)", "",
              "| run | " + " | ".join(f"task {t}" for t in all_tasks) + " | mean |",
              "|---|" + "---|" * (len(all_tasks) + 1)]
    for r in runs:
        R = _seed_mean(r["accuracy_matrix"])
        diag = {t: R[i][i] for i, t in enumerate(r["tasks"])}
        paper = PAPER.get(r["label"], {}).get("per_task")
        cells = []
        for t in all_tasks:
            if t in diag:
                ref = f" ({paper[t]:.2f})" if paper else ""
                cells.append(f"{diag[t]:.2f}{ref}")
            else:
                cells.append("")
        lines.append(f"| {r['label']} `{r['folder']}` | " + " | ".join(cells)
                     + f" | {sum(diag.values()) / len(diag):.2f} |")
    lines += ["", "## Continual-learning metrics (mean +- SEM over seeds; paper's mean in parentheses)", "",
              "| run | " + " | ".join(METRIC_NAMES[k] for k in METRIC_KEYS) + " |",
              "|---|" + "---|" * len(METRIC_KEYS)]
    for r in runs:
        mean, sem = r["metrics"]["mean"], r["metrics"]["sem"]
        paper = PAPER.get(r["label"], {})
        cells = []
        for k in METRIC_KEYS:
            ref = f" ({_fmt(paper.get(k), 3 if k == 'bwt_plus' else 2)})" if k in paper else ""
            cells.append(f"{mean[k]:.3f} +- {sem[k]:.3f}{ref}")
        lines.append(f"| {r['label']} `{r['folder']}` | " + " | ".join(cells) + " |")
    lines += readings_table(runs)
    lines += findings_table(runs)
    lines += paper_gap_table(runs)
    lines += wall_time_line(runs)
    multi = [r for r in runs if len(r["tasks"]) > 1]
    for r in multi:
        R = _seed_mean(r["accuracy_matrix"])
        n = len(r["tasks"])
        lines += ["", f"## R matrix of {r['label']} `{r['folder']}` (row: after training task; column: evaluated "
                  "task; mean over seeds)", "", "| after \\ on | " + " | ".join(f"task {t}" for t in r["tasks"]) + " |",
                  "|---|" + "---|" * n]
        for i, ti in enumerate(r["tasks"]):
            lines.append(f"| task {ti} | " + " | ".join(f"{v:.2f}" for v in R[i]) + " |")
    lines += ["", "The paper's numbers are over all six tasks with 12M-24M policy steps per task; a run over "
              "fewer tasks or a smaller budget is not the same experiment.", ""]
    if notes is not None:
        lines += [notes.rstrip(), ""]
    return "\n".join(lines)


def plot_curves(runs: list[dict], path: Path) -> None:
    """One panel per run of two or more tasks (all runs if none has): each task's eval success (mean over
    seeds, a band of +- SEM), tasks in sequence, the task boundaries marked. Beside it, ``<path>_R.png``: the
    mean R matrix of each multi-task run, side by side (both drawn by :mod:`hnppo_jax.plots`)."""
    import numpy as np

    from hnppo_jax import plots

    plt = plots.pyplot()
    multi = [r for r in runs if len(r["tasks"]) > 1]
    runs = multi or runs

    fig, axes = plt.subplots(len(runs), 1, figsize=(8, 2.2 * len(runs) + 0.6), squeeze=False)
    for ax, r in zip(axes[:, 0], runs):
        plots.draw_curves(ax, r.get("curves", []), scale=1e6)
        ax.set_title(f"{r['label']} `{r['folder']}` ({len(r['seeds'])} seed{'s' if len(r['seeds']) > 1 else ''})",
                     fontsize=8)
        ax.set_ylabel("eval success", fontsize=8)
    axes[-1, 0].set_xlabel("policy steps per seed (millions), tasks in sequence")
    fig.tight_layout()
    plots.save_figure(fig, path, dpi=100)
    plt.close(fig)
    if not multi:
        return
    fig, axes = plt.subplots(1, len(multi), figsize=(3.2 * len(multi), 3.2), squeeze=False)
    for ax, r in zip(axes[0], multi):
        plots.draw_r_matrix(ax, np.asarray(_seed_mean(r["accuracy_matrix"]), np.float64), r["tasks"])
        ax.set_title(f"{r['label']}\n{r['folder']}", fontsize=7)
    axes[0, 0].set_ylabel("after training task", fontsize=7)
    fig.tight_layout()
    plots.save_figure(fig, r_matrix_path(path), dpi=100)
    plt.close(fig)


def r_matrix_path(path: Path) -> Path:
    return path.with_name(path.stem + "_R" + path.suffix)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders holding results.json")
    p.add_argument("--out", type=Path, default=None, help="write the markdown here (default: print it)")
    p.add_argument("--plot", type=Path, default=None,
                   help="write a learning-curve PNG here (and the R matrices beside it, as <name>_R.png)")
    p.add_argument("--title", default="Results", help="the page's heading (default: Results)")
    p.add_argument("--notes", type=Path, default=None,
                   help="a markdown file appended after the generated tables (hand-written reading of them)")
    p.add_argument("--paired", nargs=2, action="append", default=[], metavar=("LEFT", "RIGHT"),
                   help="compare two configurations seed by seed: LEFT and RIGHT are comma-separated run folders "
                        "(one configuration a side, pooled over disjoint seeds; both sides on the same seeds). "
                        "Repeatable")
    return p


def main(argv=None):
    p = build_parser()
    args = p.parse_args(argv)
    if args.out is not None and args.out.exists() and args.out.is_dir():
        p.error(f"--out {args.out} is a directory; name the markdown file to write")
    notes = None
    if args.notes is not None:
        if not args.notes.is_file():
            p.error(f"--notes {args.notes} not found")
        notes = args.notes.read_text()
    runs = [load_run(folder) for folder in args.runs]
    loaded = {r["folder"]: r for r in runs}
    paired_rows = []
    for left, right in args.paired:  # every pair read before anything is written
        sides = [[loaded.get(str(Path(f))) or load_run(Path(f)) for f in side.split(",") if f]
                 for side in (left, right)]
        try:
            paired_rows.append(paired_row(*sides))
        except ValueError as exc:
            p.error(f"--paired {left} {right}: {exc}")
    command = "python -m experiments.report " + " ".join(str(f) for f in args.runs)
    for flag, value in (("--out", args.out), ("--plot", args.plot), ("--notes", args.notes)):
        if value is not None:
            command += f" {flag} {value}"
    for left, right in args.paired:
        command += f" --paired {left} {right}"
    if args.title != "Results":
        command += f" --title {shlex.quote(args.title)}"
    images = None
    if args.plot is not None:  # embedded, relative to the page
        import os

        here = (args.out.parent if args.out is not None else Path.cwd()).resolve()
        rel = lambda p: os.path.relpath(p.resolve(), here)  # noqa: E731
        images = [("Learning curves: eval success per task, mean +- SEM over seeds", rel(args.plot)),
                  ("R matrices (mean over seeds)", rel(r_matrix_path(args.plot)))]
    text = render(runs, title=args.title, notes=notes, command=command, images=images, paired_rows=paired_rows)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    else:
        sys.stdout.write(text)
    if args.plot is not None:
        plot_curves(runs, args.plot)
    return text


if __name__ == "__main__":
    main()
