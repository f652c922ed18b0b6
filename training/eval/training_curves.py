"""Training curves (unassisted and training success, mean reward vs samples) of a run, as a plotly HTML figure.

    python -m fallrec.training.eval.training_curves runs/NAME --out curves.html [--csv runs/NAME/curves.csv]

A run's curves come from its TensorBoard events (tb/) and from `curves.csv` beside them when there is one: the
handed-over campaign commits that compact table (a few hundred kB) instead of its events (~4 MB per 1000
iterations), so a fresh machine that resumes it still draws the whole run. `--csv` writes the table.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import plotly.graph_objects as go
from plotly.subplots import make_subplots
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

CURVES = (("Train/unassisted_success", "unassisted success (probe slice)"),
          ("Train/success_rate", "success rate (with training aids)"), ("Train/mean_reward", "mean episode return"))


# Kept in curves.csv besides the plotted curves: what a reader of the campaign needs to see next to them.
EXTRA_TAGS = ("Policy/mean_std", "Curriculum/assist_force_fraction", "Curriculum/randomization_scale")
CSV_NAME = "curves.csv"


def read_curves(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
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


def write_csv(curves: dict[str, list[tuple[int, float]]], path: Path) -> None:
    tags = [t for t, _ in CURVES] + [t for t in EXTRA_TAGS if t in curves]
    values = {tag: dict(curves.get(tag, [])) for tag in tags}
    steps = sorted({s for v in values.values() for s in v})
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", *tags])
        for s in steps:
            w.writerow([s, *(f"{values[t][s]:.6g}" if s in values[t] else "" for t in tags)])


def figure(curves: dict[str, list[tuple[int, float]]], samples_per_iteration: int, title: str) -> go.Figure:
    fig = make_subplots(rows=1, cols=len(CURVES), subplot_titles=[label for _, label in CURVES])
    for col, (tag, label) in enumerate(CURVES, start=1):
        points = sorted(dict(curves.get(tag, [])).items())  # a resumed run rewrites its last steps: keep the newest
        fig.add_trace(go.Scatter(x=[s * samples_per_iteration / 1e6 for s, _ in points], y=[v for _, v in points],
                                 mode="lines", name=label), row=1, col=col)
        fig.update_xaxes(title_text="samples (millions)", row=1, col=col)
    fig.update_layout(title=title, showlegend=False, height=380, width=1400)
    return fig


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--samples-per-iteration", type=int, default=512 * 24)
    p.add_argument("--csv", type=Path, help="also write the curves as a table (curves.csv of a handed-over run)")
    a = p.parse_args(argv)
    if not (a.run_dir / "tb").is_dir() and not (a.run_dir / CSV_NAME).is_file():
        p.error(f"{a.run_dir} has neither a tb/ folder nor {CSV_NAME}")
    curves = read_curves(a.run_dir)
    figure(curves, a.samples_per_iteration, f"training curves: {a.run_dir.name}").write_html(
        a.out, include_plotlyjs="directory")  # one plotly.min.js beside the reports, not 4.7 MB in each
    print(f"wrote {a.out}")
    if a.csv:
        write_csv(curves, a.csv)
        print(f"wrote {a.csv}")


if __name__ == "__main__":
    main()
