"""`fallrec-compare REFERENCE.json OTHER.json [...]`: saved fallrec-eval reports side by side, paired trial by trial.

Two evaluations of different checkpoints on the same trials (same seed, count, postures, suites: every setting of
`evaluate.trial_settings`) can be compared without running either again: each report keeps its per-trial outcomes
(`trial_outcomes`, S / N / F / U). This pairs the first checkpoint of every report with the first one of the
reference (`eval/metrics.py` `paired_success`: difference ± its standard error over trials, McNemar's exact p)
and lists each one's success overall and by start posture. Reports whose trials differ are refused, naming the
settings that differ. A report with several checkpoints: `PATH.json:K` takes its K-th (from 0). A Table III
campaign report (`assets/policy/eval/table3_<budget>.json`) holds its fallrec-eval report under `eval`; K then
counts its trained rows in table order.

    fallrec-compare runs/a/eval/selection-400-seed11-it1300.json runs/b/eval/selection-400-seed11-it1300.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fallrec.training.eval.config import EvalError
from fallrec.training.eval.evaluate import differing_settings, trial_settings
from fallrec.training.eval.metrics import paired_success
from fallrec.training.eval.report import success_of_codes


@dataclass(frozen=True)
class Entry:
    label: str            # the report's path (and :K)
    name: str             # the checkpoint's name in the report
    settings: dict        # the report's trial settings
    outcomes: str         # one letter per trial, S = success
    per_posture: dict     # posture -> success (%)

    @property
    def success(self) -> np.ndarray:
        return success_of_codes(self.outcomes)


def load_entry(spec: str) -> Entry:
    """`PATH.json` or `PATH.json:K`: the K-th (default first) checkpoint of a saved fallrec-eval --json report."""
    path, index = spec, 0
    head, sep, tail = spec.rpartition(":")
    if sep and tail.isdigit():
        path, index = head, int(tail)
    try:
        report = json.loads(Path(path).read_text())
        if "config" not in report and isinstance(report.get("eval"), dict):  # a Table III campaign's report
            report = report["eval"]
        config, checkpoint = report["config"], report["checkpoints"][index]
    except FileNotFoundError:
        raise EvalError(f"{spec}: no such file") from None
    except IndexError:
        raise EvalError(f"{spec}: the report has {len(report['checkpoints'])} checkpoints") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise EvalError(f"{spec}: not a fallrec-eval --json report ({err})") from None
    if "trial_outcomes" not in checkpoint:
        raise EvalError(f"{spec}: no per-trial outcomes (written before they were recorded); evaluate it again")
    per_posture = {p: v["success"]["mean"] for p, v in (checkpoint.get("per_posture") or {}).items()}
    return Entry(spec, checkpoint["name"], trial_settings(config), checkpoint["trial_outcomes"], per_posture)


def check_same_trials(reference: Entry, other: Entry) -> None:
    a, b = reference.settings, other.settings
    differ = differing_settings(a, b)
    if differ or len(reference.outcomes) != len(other.outcomes):
        what = ", ".join(f"{k} ({a.get(k)!r} / {b.get(k)!r})" for k in differ) or "the number of trials"
        raise EvalError(f"{other.label} ran other trials than {reference.label}: {what}")


def compare(specs: list[str]) -> tuple[list[Entry], list[dict | None]]:
    """The entries and, for each, its pairing with the first (None for the first itself)."""
    entries = [load_entry(s) for s in specs]
    for other in entries[1:]:
        check_same_trials(entries[0], other)
    ref = entries[0].success
    return entries, [None] + [paired_success(ref, e.success) for e in entries[1:]]


def markdown(entries: list[Entry], pairs: list[dict | None]) -> str:
    postures = list(dict.fromkeys(p for e in entries for p in e.per_posture))
    header = ["report", "checkpoint", "success (%)", *postures, "vs the first (points)", "McNemar p"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for e, p in zip(entries, pairs, strict=True):
        cells = [f"`{e.label}`", e.name, f"{e.success.mean():.2f}",
                 *(f"{e.per_posture[k]:.1f}" if k in e.per_posture else "-" for k in postures),
                 "—" if p is None else f"{p['difference']:+.2f} ± {p['spread']:.2f}",
                 "—" if p is None else f"{p['mcnemar_p']:.3g}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n{len(entries[0].outcomes)} trials each; ± is the standard error over trials.\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fallrec-compare", description=__doc__.split("\n\n")[0])
    p.add_argument("reports", nargs="+", metavar="REPORT.json[:K]",
                   help="saved fallrec-eval --json reports on the same trials; the first is the reference")
    args = p.parse_args(argv)
    if len(args.reports) < 2:
        p.error("give the reference and at least one other report")
    try:
        print(markdown(*compare(args.reports)), end="")
    except EvalError as err:
        print(f"fallrec-compare: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
