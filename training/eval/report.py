"""Evaluation results -> JSON numbers, a Table III markdown report and a plotly figure (Fig. 3 layout).

`summarize` turns one checkpoint's per-trial arrays into JSON-ready numbers; `markdown` and `figure_html` read
only that JSON, so a report can be rebuilt from a saved --json file.
"""

from __future__ import annotations

import html
from dataclasses import dataclass

import numpy as np

from .conditions import DIRECTIONS, FRICTION_BANDS, TAN_15, breakdown, per_trial_json
from .metrics import COLUMNS, OUTCOMES, STAND_QUANTITIES, bootstrap_mean, bootstrap_ratio, paired_success

# /2: M_f, S_m and E in the paper's (HoST's) reading, the earlier ones as *_cum, *_rad2, *_total; ground conditions.
SCHEMA = "fallrec-eval/2"
STAGES = (1, 2, 3)  # get-up stages (sim/rewards.getup_stage_of), not training stages
STAGE_NAMES = {1: "Get-up stage I", 2: "Get-up stage II", 3: "Get-up stage III"}
# Metrics averaged over successful trials only: a robot lying still scores perfectly on smoothness,
# energy and safety, so averaging over failures would reward failing.
MOTION_METRICS = tuple(k for k in COLUMNS if k != "success")
# Number formats of the tables; S_m in rad^2 per action is small, so it gets an exponent.
FORMATS = {"success": ".2f", "feet_movement": ".4f", "feet_movement_cum": ".2f", "smoothness": ".4f",
           "smoothness_rad2": ".3e", "energy": ".3f", "energy_total": ".3f", "torque_safety": ".4f",
           "joint_range_safety": ".4f", "expert_variance": ".3f", "fraction": ".3f", "seconds": ".2f"}


@dataclass
class PushStats:
    """Per-trial push counts. A push is recovered if the robot stands again at the end of its window."""

    magnitude_mps: float
    window_s: float
    applied: np.ndarray       # (n,) pushes per trial (only those whose window fits in the episode)
    recovered: np.ndarray     # (n,)
    knocked_down: np.ndarray  # (n,) pushes after which the base went below the fall height


@dataclass
class CheckpointResult:
    """Everything measured for one checkpoint (or the limp/hold baseline)."""

    name: str
    source: str                     # path, or "limp"/"hold"
    kind: str                       # "policy", "limp" or "hold"
    metadata: dict
    postures: tuple[str, ...]
    trial_posture: np.ndarray       # (n,) index into postures
    per_trial: dict[str, np.ndarray]  # metric -> (n,)
    gate_sum: np.ndarray | None     # (P, 3, E) sum of gate weights per posture and get-up stage, None without MoE
    gate_steps: np.ndarray          # (P, 3) steps counted per posture and get-up stage
    pushes: PushStats | None
    elapsed_s: float
    cpu_s: float = 0.0              # process CPU time, all threads
    unstable_resets: int = 0        # robots the env reset for exploding physics (failed trials)
    group: str = "Baselines"        # Table III section: "Baselines", "Ablations" or "Training routes"
    description: str = ""
    compute: dict | None = None     # controller wall time per control step (rollout.compute_summary)
    conditions: dict[str, np.ndarray] | None = None  # per trial (n,): conditions.trial_conditions


def _population(per_trial: dict[str, np.ndarray], keep: np.ndarray, rng: np.random.Generator,
                n_resamples: int) -> dict:
    """Success over all kept trials; motion metrics over the kept trials that succeeded."""
    ok = keep & (per_trial["success"] > 0)
    out = {"trials": int(keep.sum()),
           "success": bootstrap_mean(per_trial["success"][keep], rng, n_resamples).as_dict()}
    for k in MOTION_METRICS:
        out[k] = bootstrap_mean(per_trial[k][ok], rng, n_resamples).as_dict()
    return out


def _outcomes(per_trial: dict[str, np.ndarray], keep: np.ndarray, rng: np.random.Generator,
              n_resamples: int) -> dict:
    """Failure kinds over all kept trials; first-stand time and feet travel over the kept trials that succeeded
    (mean, median and 90th percentile). Reports made before feet travel was measured lack it."""
    ok = keep & (per_trial["success"] > 0)
    out = {k: bootstrap_mean(per_trial[k][keep], rng, n_resamples).as_dict()
           for k in OUTCOMES if k not in STAND_QUANTITIES}
    for k in STAND_QUANTITIES:
        if k not in per_trial:
            continue
        v = per_trial[k][ok]
        out[k] = bootstrap_mean(v, rng, n_resamples).as_dict()
        out[f"{k}_p50"], out[f"{k}_p90"] = (
            (float(np.percentile(v, 50)), float(np.percentile(v, 90))) if v.size else (None, None))
    return out


def _all_trials(per_trial: dict[str, np.ndarray], rng: np.random.Generator, n_resamples: int) -> dict:
    return {k: bootstrap_mean(per_trial[k], rng, n_resamples).as_dict() for k in MOTION_METRICS}


# One letter per trial in the JSON (trial order = the env's, the same for every checkpoint of a run), so runs
# can be compared trial by trial later: succeeded, never stood, stood then fell, unstable; "-" if not recorded.
OUTCOME_CODES = {"success": "S", "never_stood": "N", "fell_after_standing": "F", "unstable": "U"}


def trial_outcome_codes(per_trial: dict[str, np.ndarray]) -> str:
    codes = np.full(per_trial["success"].shape, "-")
    for key, letter in OUTCOME_CODES.items():
        if key in per_trial:
            codes[per_trial[key] > 0] = letter
    return "".join(codes)


def success_of_codes(codes: str) -> np.ndarray:
    """Per-trial success (100 or 0) of a report's outcome letters (trial_outcome_codes)."""
    return 100.0 * (np.frombuffer(codes.encode(), dtype="S1") == OUTCOME_CODES["success"].encode())


def summarize(result: CheckpointResult, rng: np.random.Generator, n_resamples: int = 1000) -> dict:
    every = np.ones(result.trial_posture.shape, bool)
    out = {
        "name": result.name, "source": result.source, "kind": result.kind, "metadata": result.metadata,
        "group": result.group, "description": result.description,
        "elapsed_s": result.elapsed_s, "cpu_s": result.cpu_s, "unstable_resets": result.unstable_resets,
        "overall": _population(result.per_trial, every, rng, n_resamples),
        "all_trials": _all_trials(result.per_trial, rng, n_resamples),
        "per_posture": {p: _population(result.per_trial, result.trial_posture == i, rng, n_resamples)
                        for i, p in enumerate(result.postures)},
        "expert_usage": None,
        "pushes": None,
        "compute": result.compute,
    }
    if "never_stood" in result.per_trial:
        out["outcomes"] = {
            "overall": _outcomes(result.per_trial, every, rng, n_resamples),
            "per_posture": {p: _outcomes(result.per_trial, result.trial_posture == i, rng, n_resamples)
                            for i, p in enumerate(result.postures)},
        }
    out["trial_outcomes"] = trial_outcome_codes(result.per_trial)
    cond = result.conditions
    out["trial_conditions"] = per_trial_json(cond) if cond else None
    out["by_condition"] = breakdown(result.per_trial["success"], cond, rng, n_resamples) if cond else None
    if result.gate_sum is not None:
        mean = result.gate_sum / np.maximum(result.gate_steps, 1)[..., None]
        mean[result.gate_steps == 0] = np.nan
        out["expert_usage"] = {
            "postures": list(result.postures), "stages": list(STAGES),
            "mean_gate_weight": [[[None if not np.isfinite(w) else float(w) for w in row] for row in per_p]
                                 for per_p in mean],
            "steps": result.gate_steps.astype(int).tolist(),
        }
    if result.pushes is not None:
        p = result.pushes
        out["pushes"] = {
            "magnitude_mps": p.magnitude_mps, "window_s": p.window_s,
            "applied": int(p.applied.sum()), "recovered": int(p.recovered.sum()),
            "knocked_down": int(p.knocked_down.sum()),
            "recovered_fraction": bootstrap_ratio(p.recovered, p.applied, rng, n_resamples).as_dict(),
        }
    return out


def paired_comparisons(results: list[CheckpointResult], reference: tuple[str, str] | None = None) -> list[dict]:
    """Trial by trial (metrics.paired_success): every checkpoint against a saved report's (name, outcome
    letters) when given, else every checkpoint after the first against the first."""
    if reference is not None:
        name, codes = reference
        pairs = [(name, success_of_codes(codes), r) for r in results]
    else:
        pairs = [(results[0].name, results[0].per_trial["success"], r) for r in results[1:]]
    return [{"reference": name, "other": r.name, **paired_success(ref, r.per_trial["success"])}
            for name, ref, r in pairs]


def build_report(results: list[CheckpointResult], config: dict, timing: dict, seed: int,
                 n_resamples: int = 1000, paired_reference: tuple[str, str] | None = None) -> dict:
    rng = np.random.default_rng(seed)
    return {"schema": SCHEMA, "config": config, "timing": timing,
            "metrics": {k: {"header": h, "better": b} for k, (h, b) in COLUMNS.items()},
            "checkpoints": [summarize(r, rng, n_resamples) for r in results],
            "paired": paired_comparisons(results, paired_reference)}


# ------------------------------------------------------------------------------------------------ markdown


def fmt(est: dict | None, key: str) -> str:
    """'mean±spread' in the metric's format; '-' where the metric has no trials (or no gate)."""
    if est is None or est.get("mean") is None:
        return "-"
    f = FORMATS[key]
    spread = est.get("spread")
    return f"{est['mean']:{f}}±{spread:{f}}" if spread is not None else f"{est['mean']:{f}}"


def _header(key: str) -> str:
    name, better = COLUMNS[key]
    return name if key == "success" else f"{name} {'↑' if better == 'up' else '↓'}"


def _table(rows: list[list[str]], header: list[str]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _range(r, unit: str, unset: str) -> str:
    if r is None:
        return unset
    text = f"{r[0]:g}" if r[0] == r[1] else f"{r[0]:g}-{r[1]:g}"
    return f"{text} {unit}" if unit else text


def _settings(cfg: dict) -> str:
    training = "training randomization" if cfg["randomize"] else "nominal"
    push = f"pushes of {cfg['push_mps']:g} m/s after standing" if cfg["push_mps"] else "no pushes"
    return (f"{cfg['trials']} trials per checkpoint over {', '.join(cfg['postures'])}; "
            f"episode {cfg['episode_s']:g} s; domain randomization {'on' if cfg['randomize'] else 'off'}; "
            f"slope {_range(cfg['slope_deg'], 'deg', 'flat')}; friction {_range(cfg['friction'], '', training)}; "
            f"payload {_range(cfg['payload_kg'], 'kg', training)}; {push}; seed {cfg['seed']}.")


def _table3_rows(cks: list[dict], keys: list[str]) -> list[list[str]]:
    """Rows under the paper's section headings (Baselines, then Ablations), then ours (Training routes), each in
    command-line order."""
    rows = []
    for group in ("Baselines", "Ablations", "Training routes"):
        members = [c for c in cks if c["group"] == group]
        if members and len({c["group"] for c in cks}) > 1:
            rows.append([f"*{group}*"] + [""] * len(keys))
        for c in members:
            label = f"{c['name']} ({c['description']})" if c["description"] else c["name"]
            rows.append([label] + [fmt(c["overall"][k], k) for k in keys])
    return rows


def _stand_quantity(o: dict, key: str) -> str:
    """mean ± s.e. (median, 90th percentile) of a quantity of the successful trials, '-' without any."""
    if o.get(f"{key}_p50") is None:
        return "-"
    return f"{fmt(o[key], 'seconds')} ({o[f'{key}_p50']:.2f}, {o[f'{key}_p90']:.2f})"


FEASIBILITY = {"all": "all slope trials", "feasible": "standing possible (μ ≥ tan θ)",
               "infeasible": "impossible (μ < tan θ)"}


def _condition_table(cks: list[dict], key: str, labels: dict[str, str]) -> str:
    """Success per condition: a row of trial counts (the same trials for every checkpoint), then one row per
    checkpoint; a cell whose count differs from the first checkpoint's names its own."""
    first = cks[0]["by_condition"][key]
    rows = [["trials"] + [str(first[k]["trials"]) for k in labels]]
    for c in cks:
        cells = c["by_condition"][key]
        rows.append([c["name"]] + [fmt(cells[k]["success"], "success")
                                   + ("" if cells[k]["trials"] == first[k]["trials"] else f" (n={cells[k]['trials']})")
                                   for k in labels])
    return _table(rows, ["Method", *labels.values()])


def _condition_sections(cks: list[dict]) -> list[str]:
    """Success by friction band, and on slopes by slope direction and physical feasibility (docs/evaluation.md)."""
    cks = [c for c in cks if c.get("by_condition")]
    if not cks:
        return []
    out = ["## Success by ground condition (%)", "",
           f"Friction μ of each trial (one coefficient for feet and ground), in bands at tan 15° = "
           f"{TAN_15:.3f} (below it a foot cannot rest on a 15° slope), 0.5 and 0.75.", "",
           _condition_table(cks, "friction", {b: b for b in FRICTION_BANDS}), ""]
    if cks[0]["by_condition"]["slope_direction"] is not None:
        out += ["Slope direction relative to the robot at the start: the angle between the slope's rising "
                "direction and the way the robot faces (from its feet to its head on the ground; an upright "
                "robot: its torso's forward axis). Uphill |angle| ≤ 45° (head uphill), downhill ≥ 135°, "
                "sideways otherwise.", "", _condition_table(cks, "slope_direction", {d: d for d in DIRECTIONS}), "",
                "Standing still on a slope of angle θ needs μ ≥ tan θ (static friction holding a foot: necessary, "
                "not sufficient). Slope success over all slope trials and over those where standing is possible:",
                "", _condition_table(cks, "feasibility", FEASIBILITY), ""]
    return out


def _num(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def _rtf(compute: dict) -> str:
    rtf = compute.get("realtime_factor_per_robot")
    return "-" if rtf is None else f"{rtf:.2f}x"


READINGS_NOTE = (
    "M_f, S_m and E are in the paper's reading, that of HoST's evaluation (docs/evaluation.md): M_f per standing "
    "step, S_m × 180/π, E until the first stand. The column after each is this project's earlier reading: "
    "M_f cum. summed over all steps after standing, S_m in rad² (unscaled), E total over the whole trial.")


def markdown(report: dict) -> str:
    cks, cfg = report["checkpoints"], report["config"]
    keys, postures = list(COLUMNS), cfg["postures"]
    metric_headers = [_header(k) for k in keys]
    out = ["# fallrec-eval", "", _settings(cfg), "",
           "Success over all trials; the other columns over successful trials (see docs/evaluation.md). "
           "± is the bootstrap standard error over trials.", "", "## Table III", "",
           _table(_table3_rows(cks, keys), ["Method", *metric_headers]), "", READINGS_NOTE, ""]
    out += ["## All trials, failures included", "",
            "The same motion metrics averaged over every trial (informative for baselines that never stand).",
            "", _table([[c["name"]] + [fmt(c["all_trials"][k], k) for k in MOTION_METRICS] for c in cks],
                       ["Method", *[_header(k) for k in MOTION_METRICS]]), "", "## Success per posture (%)", ""]
    rows = [[c["name"]] + [fmt(c["per_posture"][p]["success"], "success") for p in postures]
            + [fmt(c["overall"]["success"], "success")] for c in cks]
    out += [_table(rows, ["Method", *postures, "all"]), ""]
    out += _condition_sections(cks)
    for c in cks:
        rows = [[p, str(c["per_posture"][p]["trials"])] + [fmt(c["per_posture"][p][k], k) for k in keys]
                for p in postures]
        out += [f"## {c['name']} per posture", "", _table(rows, ["Posture", "trials", *metric_headers]), ""]
    explained = [c for c in cks if c.get("outcomes")]
    if explained:
        failures = ("never_stood", "fell_after_standing", "unstable")
        rows = []
        for c in explained:
            for where, o, pop in [("all", c["outcomes"]["overall"], c["overall"])] + [
                    (p, c["outcomes"]["per_posture"][p], c["per_posture"][p]) for p in postures]:
                rows.append([f"{c['name']}, {where}", fmt(pop["success"], "success"),
                             *[fmt(o[k], "success") for k in failures],
                             *[_stand_quantity(o, k) for k in STAND_QUANTITIES]])
        out += ["## Outcomes", "",
                "Every trial succeeds, never stands, stands and then falls (base below the fall height) or is "
                "reset as unstable; first stand, and the horizontal path length of both feet after it (catch "
                "steps): mean ± s.e. (median, 90th percentile) over successful trials.",
                "", _table(rows, ["Method, postures", "success (%)", *[OUTCOMES[k] for k in failures],
                                  *[OUTCOMES[k] for k in STAND_QUANTITIES]]), ""]
    if report.get("paired"):
        rows = [[p["other"], str(p["trials"]), str(p["both"]), str(p["only_reference"]), str(p["only_other"]),
                 f"{p['difference']:+.2f} ± {_num(p['spread'], '.2f')}", f"{p['mcnemar_p']:.3g}"]
                for p in report["paired"]]
        out += [f"## Paired against {report['paired'][0]['reference']}", "",
                "The same trials, trial by trial: only the trials one side alone succeeded in decide the "
                "difference (other - reference, ± its standard error over trials); p: McNemar's exact test.", "",
                _table(rows, ["Method", "trials", "both succeeded", "only reference", "only this",
                              "difference (points)", "p"]), ""]
    pushed = [c for c in cks if c["pushes"] is not None]
    if pushed:
        rows = [[c["name"], str(c["pushes"]["applied"]), str(c["pushes"]["recovered"]),
                 str(c["pushes"]["knocked_down"]), fmt(c["pushes"]["recovered_fraction"], "fraction")]
                for c in pushed]
        out += [f"## Pushes of {cfg['push_mps']} m/s", "",
                _table(rows, ["Method", "pushes", "recovered", "knocked down", "recovered fraction"]), ""]
    metered = [c for c in cks if c.get("compute")]
    if metered:
        rows = [[c["name"], f"{c['compute']['robots_per_step']:g}", f"{c['compute']['control_ms_per_step']:.2f}",
                 f"{c['compute']['control_ms_per_robot_step']:.3f}", _rtf(c["compute"])] for c in metered]
        out += ["## Controller compute", "",
                "Wall time of the controller alone per 20 ms control step (policy forward, or the planner's "
                "sampling), batched over the robots of a batch; real-time factor = control step / time per robot.",
                "", _table(rows, ["Method", "robots per step", "ms per step", "ms per robot-step",
                                  "real-time factor per robot"]), ""]
    t = report["timing"]
    out += ["## Timing", "", f"{t['total_s']:.1f} s wall, {t.get('cpu_s', 0.0):.1f} s CPU in all, "
            f"{t['threads']} physics threads; "
            + "; ".join(f"{c['name']}: {c['elapsed_s']:.1f} s wall, {c['cpu_s']:.1f} s CPU, "
                        f"{c['unstable_resets']} unstable" for c in cks)
            + ". An unstable robot (exploding physics) is reset by the env and counts as a failed trial."]
    return "\n".join(out) + "\n"


# ------------------------------------------------------------------------------------------------ figure


def expert_usage_figure(ck: dict):
    """3 get-up stages x postures grid of mean gate weight per expert (Fig. 3 layout)."""
    from plotly.colors import qualitative
    from plotly.subplots import make_subplots

    usage = ck["expert_usage"]
    postures, steps = usage["postures"], usage["steps"]
    titles = [f"{STAGE_NAMES[s]}: {p} (n={steps[pi][si]})" for si, s in enumerate(usage["stages"])
              for pi, p in enumerate(postures)]
    fig = make_subplots(rows=len(usage["stages"]), cols=len(postures), subplot_titles=titles,
                        shared_yaxes=True, vertical_spacing=0.1)
    weights = usage["mean_gate_weight"]
    n_experts = len(weights[0][0])
    experts = [f"E{i + 1}" for i in range(n_experts)]
    colors = [qualitative.Plotly[i % len(qualitative.Plotly)] for i in range(n_experts)]
    for pi in range(len(postures)):
        for si in range(len(usage["stages"])):
            w = [np.nan if v is None else v for v in weights[pi][si]]
            fig.add_bar(x=experts, y=w, row=si + 1, col=pi + 1, showlegend=False, marker_color=colors,
                        hovertemplate="%{x}: %{y:.3f}<extra></extra>")
    fig.update_yaxes(range=[0, 1])
    fig.update_layout(title=f"Expert usage: {ck['name']} (mean gate weight per get-up stage and initial posture)",
                      height=260 * len(usage["stages"]), width=max(900, 270 * len(postures)))
    return fig


def success_figure(report: dict):
    import plotly.graph_objects as go

    postures = report["config"]["postures"]
    fig = go.Figure()
    for c in report["checkpoints"]:
        ests = [c["per_posture"][p]["success"] for p in postures] + [c["overall"]["success"]]
        fig.add_bar(name=c["name"], x=[*postures, "all"], y=[e["mean"] for e in ests],
                    error_y={"type": "data", "array": [e["spread"] for e in ests]})
    fig.update_layout(title="Success per initial posture (%)", barmode="group", yaxis={"range": [0, 100]},
                      height=420, width=900)
    return fig


def condition_figure(report: dict):
    """Success by friction band and, on slopes, by slope direction and feasibility: grouped bars per checkpoint."""
    import plotly.graph_objects as go

    groups = (("friction", {b: b for b in FRICTION_BANDS}),
              ("slope_direction", {d: f"slope {d}" for d in DIRECTIONS}), ("feasibility", FEASIBILITY))
    fig = go.Figure()
    for c in report["checkpoints"]:
        cells = [(label, c["by_condition"][key][k]["success"]) for key, labels in groups
                 if c["by_condition"][key] is not None for k, label in labels.items()]
        fig.add_bar(name=c["name"], x=[label for label, _ in cells], y=[e["mean"] for _, e in cells],
                    error_y={"type": "data", "array": [e["spread"] for _, e in cells]})
    fig.update_layout(title="Success by ground condition (%)", barmode="group", yaxis={"range": [0, 100]},
                      height=420, width=900)
    return fig


def _html_table(rows: list[list[str]], header: list[str]) -> str:
    def cells(tag: str, values: list[str]) -> str:
        return "".join(f"<{tag} style='padding:2px 8px;text-align:left;border-bottom:1px solid #ddd'>"
                       f"{html.escape(v.strip('*'))}</{tag}>" for v in values)

    return ("<table style='border-collapse:collapse'><tr>" + cells("th", header) + "</tr>"
            + "".join(f"<tr>{cells('td', r)}</tr>" for r in rows) + "</table>")


def table3_html(report: dict) -> str:
    """Table III (every column, the paper's readings and ours) as in the markdown report."""
    keys = list(COLUMNS)
    return ("<h3>Table III</h3>" + _html_table(_table3_rows(report["checkpoints"], keys),
                                               ["Method", *[_header(k) for k in keys]])
            + f"<p>{html.escape(READINGS_NOTE)} Success over all trials, the other columns over successful "
            "trials; ± is the bootstrap standard error.</p>")


def figure_html(report: dict) -> str:
    figs = [success_figure(report)]
    if all(c.get("by_condition") for c in report["checkpoints"]):
        figs.append(condition_figure(report))
    figs += [expert_usage_figure(c) for c in report["checkpoints"] if c["expert_usage"] is not None]
    # plotly.js from a plotly.min.js beside the page (write_figure puts it there): one 4.7 MB copy per folder of
    # reports instead of one per report, and the page still opens offline.
    divs = [table3_html(report)] + [f.to_html(full_html=False, include_plotlyjs="directory" if i == 0 else False)
                                     for i, f in enumerate(figs)]
    if not any(c["expert_usage"] is not None for c in report["checkpoints"]):
        divs.append("<p>No checkpoint here has an MoE gate, so there is no expert-usage panel.</p>")
    title = html.escape(", ".join(c["name"] for c in report["checkpoints"]))
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>fallrec-eval: {title}</title></head>"
            f"<body style='font-family:sans-serif'>{''.join(divs)}</body></html>\n")


def write_figure(path, page: str) -> None:
    """Write an HTML page of `figure_html` and, once per folder, the plotly.min.js it loads."""
    from pathlib import Path

    from plotly.offline import get_plotlyjs

    path = Path(path)
    path.write_text(page)
    js = path.parent / "plotly.min.js"
    if not js.exists():
        js.write_text(get_plotlyjs())
