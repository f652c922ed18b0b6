"""Training curves (unassisted and training success, mean reward vs samples) of a run, as a plotly HTML figure.

    python -m fallrec.training.eval.training_curves runs/NAME --out curves.html
"""

from __future__ import annotations

import argparse
from pathlib import Path

import plotly.graph_objects as go
from plotly.subplots import make_subplots
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

CURVES = (("Train/unassisted_success", "unassisted success (probe slice)"),
          ("Train/success_rate", "success rate (with training aids)"), ("Train/mean_reward", "mean episode return"))


def read_curves(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag, _ in CURVES if tag in acc.Tags()["scalars"]}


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
    a = p.parse_args(argv)
    if not (a.run_dir / "tb").is_dir():
        p.error(f"{a.run_dir} has no tb/ folder")
    figure(read_curves(a.run_dir), a.samples_per_iteration, f"training curves: {a.run_dir.name}").write_html(
        a.out, include_plotlyjs="directory")  # one plotly.min.js beside the reports, not 4.7 MB in each
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
