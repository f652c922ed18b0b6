"""fallrec-compare (eval/compare.py): saved reports paired trial by trial, on the same trials only."""

from __future__ import annotations

import json

import pytest

from fallrec.training.eval import compare
from fallrec.training.eval.config import EvalError
from fallrec.training.eval.metrics import paired_success


def report(path, outcomes: str, seed: int = 11, name: str = "ckpt", extra: int = 0, threads: int = 2):
    checkpoint = {"name": name, "trial_outcomes": outcomes,
                  "per_posture": {"left": {"success": {"mean": 50.0}}, "right": {"success": {"mean": 25.0}}}}
    data = {"config": {"seed": seed, "trials": len(outcomes), "threads": threads},
            "checkpoints": [checkpoint] * (1 + extra)}
    path.write_text(json.dumps(data))
    return str(path)


def test_reports_on_the_same_trials_pair_trial_by_trial(tmp_path):
    a = report(tmp_path / "a.json", "SSNNSFSS")
    b = report(tmp_path / "b.json", "SNSSSSSU", name="other", extra=1)
    entries, pairs = compare.compare([a, f"{b}:1"])
    assert pairs[0] is None and [e.name for e in entries] == ["ckpt", "other"]
    expected = paired_success(entries[0].success, entries[1].success)
    assert pairs[1] == expected and expected["only_reference"] == 2 and expected["only_other"] == 3
    text = compare.markdown(entries, pairs)
    assert "| 62.50 | 50.0 | 25.0 |" in text and f"{expected['difference']:+.2f} ± " in text
    assert compare.main([a, b]) == 0
    campaign = tmp_path / "table3.json"  # a Table III report holds its fallrec-eval report under "eval"
    campaign.write_text(json.dumps({"schema": "fallrec-table3/1", "rows": [], "eval": json.loads(open(b).read())}))
    assert compare.compare([a, f"{campaign}:1"])[1][1] == expected


def test_other_trials_a_missing_file_or_a_bad_index_are_refused(tmp_path, capsys):
    a = report(tmp_path / "a.json", "SSNN")
    threads = report(tmp_path / "t.json", "SNSN", threads=1)  # threads do not define the trials: it pairs
    compare.compare([a, threads])
    with pytest.raises(EvalError, match=r"ran other trials than .*seed \(11 / 0\)"):
        compare.compare([a, report(tmp_path / "s.json", "SSNN", seed=0)])
    with pytest.raises(EvalError, match="ran other trials .*trials \\(4 / 5\\)"):
        compare.compare([a, report(tmp_path / "n.json", "SSNNS")])
    with pytest.raises(EvalError, match="no such file"):
        compare.load_entry(str(tmp_path / "nope.json"))
    with pytest.raises(EvalError, match="the report has 1 checkpoints"):
        compare.load_entry(f"{a}:3")
    (tmp_path / "bad.json").write_text("{")
    assert compare.main([a, str(tmp_path / "bad.json")]) == 2
    assert "not a fallrec-eval --json report" in capsys.readouterr().err
