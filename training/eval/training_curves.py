"""Training curves (the check's and the probe's unassisted success, training success, mean reward) of one or more
runs, against samples and against training compute time, as a plotly HTML figure.

    python -m fallrec.training.eval.training_curves runs/NAME [runs/OTHER ...] --out curves.html
        [--csv runs/NAME/curves.csv]

A run's curves come from its TensorBoard events (tb/) and from `curves.csv` beside them when there is one: the
handed-over campaign commits that compact table (a few hundred kB) instead of its events (~4 MB per 1000
iterations), so a fresh machine that resumes it still draws the whole run. `--csv` writes the table (one run).
A run started `--init-from` another run's checkpoint continues its iteration and sample counts; when that parent
run is drawn too, its compute time up to the fork is added to the child's, so both lines share the time axis.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Callable
from itertools import accumulate
from pathlib import Path

import plotly.graph_objects as go
from plotly.subplots import make_subplots
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from fallrec.training.rl.check import POSTURES

CURVES = (("Check/success", "unassisted success of the mean policy (check)"),
          ("Train/unassisted_success", "unassisted success (probe slice)"),
          ("Train/success_rate", "success rate (with training aids)"), ("Train/mean_reward", "mean episode return"))
# Seconds per iteration, summed into the compute-time axis (pauses between iterations are not counted): the
# iteration's wall time where it was logged (an overlapped iteration takes less than its collect + learn, which
# ran side by side), else collect + learn.
WALL_TAG = "Perf/iteration_time"
TIME_TAGS = ("Perf/collection_time", "Perf/learning_time")
CHECK_TIME_TAG = "Perf/check_time"  # a check (rl/check.py) runs after its iteration: added on top
# Kept in curves.csv besides the plotted curves: what a reader of the campaign needs to see next to them.
EXTRA_TAGS = ("Policy/mean_std", "Curriculum/assist_force_fraction", "Curriculum/randomization_scale", *TIME_TAGS,
              WALL_TAG, CHECK_TIME_TAG, "Perf/compute_hours", "Check/never_stood", "Check/fell_after_standing",
              *(f"Check/success_{p}" for p in POSTURES), "Recipe/phase")
CSV_NAME = "curves.csv"
MAX_POINTS = 1500  # per line of the figure (the csv keeps every iteration)

Curves = dict[str, list[tuple[int, float]]]


def read_curves(run_dir: Path) -> Curves:
    """Tag -> [(iteration, value)], curves.csv first, then the TensorBoard events (newer values win)."""
    out: dict[str, dict[int, float]] = {}
    table = run_dir / CSV_NAME
    if table.is_file():
        with table.open() as f:
            for row in csv.DictReader(f):
                for tag, value in row.items():
                    if tag != "iteration" and value != "":
                        out.setdefault(tag, {})[int(row["iteration"])] = float(value)
    if (run_dir / "tb").is_dir():
        acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
        acc.Reload()
        tags = acc.Tags()["scalars"]
        for tag in [t for t, _ in CURVES] + list(EXTRA_TAGS):
            if tag in tags:
                out.setdefault(tag, {}).update({e.step: e.value for e in acc.Scalars(tag)})
    return {tag: sorted(points.items()) for tag, points in out.items()}


def write_csv(curves: Curves, path: Path) -> None:
    tags = [t for t, _ in CURVES] + [t for t in EXTRA_TAGS if t in curves]
    values = {tag: dict(curves.get(tag, [])) for tag in tags}
    steps = sorted({s for v in values.values() for s in v})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", *tags])
        for s in steps:
            w.writerow([s, *(f"{values[t][s]:.6g}" if s in values[t] else "" for t in tags)])


def iteration_seconds(curves: Curves) -> dict[int, float]:
    """Iteration -> its training compute in seconds (WALL_TAG where logged, else the sum of TIME_TAGS), plus the
    check after it, if one ran."""
    per_it: dict[int, float] = {}
    for tag in TIME_TAGS:
        for it, seconds in curves.get(tag, []):
            per_it[it] = per_it.get(it, 0.0) + seconds
    per_it.update(curves.get(WALL_TAG, []))
    for it, seconds in curves.get(CHECK_TIME_TAG, []):
        per_it[it] = per_it.get(it, 0.0) + seconds
    return per_it


def compute_hours(curves: Curves, start_iteration: int = 0, offset_h: float = 0.0) -> dict[int, float]:
    """Iteration -> training compute in hours since the run's first iteration, plus offset."""
    per_it = {it: seconds for it, seconds in iteration_seconds(curves).items() if it > start_iteration}
    steps = sorted(per_it)
    return {s: offset_h + h for s, h in zip(steps, accumulate(per_it[s] / 3600 for s in steps), strict=True)}


def _config(run_dir: Path) -> dict:
    config = run_dir / "config.json"
    return json.loads(config.read_text()) if config.is_file() else {}


def parent_of(run_dir: Path) -> tuple[Path, int] | None:
    """(parent run dir, fork iteration) of a run started --init-from, from its config.json."""
    init = _config(run_dir).get("init_from")
    if not init or "iteration" not in init:
        return None
    return Path(init["checkpoint"]).parent.parent, int(init["iteration"])


def samples_at(run_dir: Path, default_per_iteration: int) -> Callable[[int], float]:
    """Iteration -> samples trained on, from the run's config.json: its batch (robots x steps x processes) per
    iteration, counted on from the parent's samples at the fork for a run started --init-from. Without a
    config.json, `default_per_iteration` from iteration 0."""
    config = _config(run_dir)
    run = config.get("run", {})
    per_iteration = default_per_iteration
    if "num_envs" in run and "preset" in run:
        per_iteration = run["num_envs"] * run["preset"]["algo"]["num_steps_per_env"] * run.get("world_size", 1)
    init = config.get("init_from") or {}
    start_it, start_samples = int(init.get("iteration", 0)), float(init.get("total_samples", 0))
    return lambda it: start_samples + (it - start_it) * per_iteration


def time_axes(runs: dict[Path, Curves]) -> dict[Path, dict[int, float]]:
    """Compute-time axis per run; a child drawn with its parent starts where the parent was at the fork."""
    axes: dict[Path, dict[int, float]] = {}

    def axis(run: Path) -> dict[int, float]:
        if run not in axes:
            fork = parent_of(run)
            parent = next((p for p in runs if fork and p.resolve() == fork[0].resolve()), None)
            if parent is None or parent == run:
                axes[run] = compute_hours(runs[run])
            else:
                up_to = [h for it, h in axis(parent).items() if it <= fork[1]]
                axes[run] = compute_hours(runs[run], fork[1], max(up_to, default=0.0))
        return axes[run]

    for run in runs:
        axis(run)
    return axes


def figure(runs: dict[Path, Curves], samples_per_iteration: int, title: str) -> go.Figure:
    """Row 1 against samples, row 2 against training compute hours; one line per run. `samples_per_iteration`
    is for runs without a config.json."""
    fig = make_subplots(rows=2, cols=len(CURVES), subplot_titles=[label for _, label in CURVES],
                        vertical_spacing=0.14)
    hours = time_axes(runs)
    for k, (run, curves) in enumerate(runs.items()):
        color = f"hsl({(210 + 140 * k) % 360}, 70%, 45%)"
        samples = samples_at(run, samples_per_iteration)
        for col, (tag, _) in enumerate(CURVES, start=1):
            points = sorted(dict(curves.get(tag, [])).items())  # a resumed run rewrites steps: keep the newest
            points = points[::max(1, len(points) // MAX_POINTS)]  # a few MB of HTML otherwise, for no visible gain
            timed = [(hours[run][s], v) for s, v in points if s in hours[run]]
            for row, xs, ys in ((1, [samples(s) / 1e6 for s, _ in points], [v for _, v in points]),
                                (2, [h for h, _ in timed], [v for _, v in timed])):
                fig.add_trace(go.Scatter(x=xs, y=ys, mode="lines", name=run.name, legendgroup=run.name,
                                         line={"color": color}, showlegend=row == 1 and col == 1), row=row, col=col)
            fig.update_xaxes(title_text="samples (millions)", row=1, col=col)
            fig.update_xaxes(title_text="training compute (hours, 2 cores)", row=2, col=col)
    fig.update_layout(title=title, height=720, width=1400)
    return fig


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dirs", type=Path, nargs="+")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--samples-per-iteration", type=int, default=512 * 24,
                   help="samples per iteration of a run without config.json (default: the cpu preset's)")
    p.add_argument("--csv", type=Path, help="also write the curves as a table (curves.csv of a handed-over run)")
    a = p.parse_args(argv)
    for run in a.run_dirs:
        if not (run / "tb").is_dir() and not (run / CSV_NAME).is_file():
            p.error(f"{run} has neither a tb/ folder nor {CSV_NAME}")
    if a.csv and len(a.run_dirs) != 1:
        p.error("--csv writes one run's table: give exactly one run directory")
    runs = {run: read_curves(run) for run in a.run_dirs}
    title = "training curves: " + ", ".join(run.name for run in a.run_dirs)
    figure(runs, a.samples_per_iteration, title).write_html(
        a.out, include_plotlyjs="directory")  # one plotly.min.js beside the reports, not 4.7 MB in each
    print(f"wrote {a.out}")
    if a.csv:
        write_csv(runs[a.run_dirs[0]], a.csv)
        print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
