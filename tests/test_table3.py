"""The Table III campaign (rl/table3.py) end to end on a tiny budget: two rows on the fake env with tiny networks,
row by row, resumable, then fallrec-eval on the same 2 trials each and one report; and the sample budget of a
recipe (Recipe.max_samples) that ends a run in whichever phase it is."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from fake_env import fake_env_factory
from rich.console import Console
from test_recipe import TINY, crash_at_step, probe_env, progress_lines

from fallrec.training.rl import table3
from fallrec.training.rl.policy_io import load_policy, read_checkpoint
from fallrec.training.rl.presets import as_json
from fallrec.training.rl.recipe import CLONE_START_FIELDS, DEFAULT_RECIPE, RecipeError, load_recipe, parse_samples
from fallrec.training.rl.train import _recipe_run, build_parser
from fallrec.training.rl.trainer import run_recipe

# tiny.toml: phase 1 runs 8 robots x 8 steps = 64 samples per iteration for 5 iterations, phase 2 16 x 8 = 128.
BUDGET = 5 * 64 + 2 * 128 + 100  # the third iteration of phase 2 would pass it


def test_a_budget_ends_the_recipe_inside_a_phase_and_a_resume_keeps_it_ended(tmp_path):
    recipe = load_recipe(str(TINY)).with_base(preset="mlp", max_samples=BUDGET)
    assert recipe.phase_preset(1).name == "tiny:second@mlp" and recipe.phase_preset(1).policy.kind == "mlp"
    console = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, env_factory=probe_env, console=console, progress=False)
    assert [int(x.split()[1]) for x in progress_lines(console)] == list(range(1, 8))
    latest = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert latest["total_samples"] == 5 * 64 + 2 * 128 <= BUDGET and latest["recipe_phase"]["budget_spent"]
    assert (tmp_path / "policy.pt").is_file()  # exported although the last phase did not finish
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["recipe"]["preset"] == "mlp" and config["recipe"]["max_samples"] == BUDGET
    again = Console(record=True, width=400)
    run_recipe(recipe, tmp_path, resume=True, env_factory=probe_env, console=again, progress=False)
    assert "spent its budget" in again.export_text() and not progress_lines(again)


def test_a_budget_reached_at_a_phase_end_runs_no_iteration_of_the_next(tmp_path):
    recipe = load_recipe(str(TINY)).with_base(max_samples=5 * 64 + 100)  # phase 2's first iteration passes it
    run_recipe(recipe, tmp_path, env_factory=probe_env, console=Console(quiet=True), progress=False)
    latest = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")
    assert latest["iteration"] == 5 and latest["recipe_phase"]["index"] == 1 and latest["recipe_phase"]["budget_spent"]
    assert (tmp_path / "policy.pt").is_file()
    with pytest.raises(RecipeError, match="max_samples must be a positive integer"):
        load_recipe(str(TINY)).with_base(max_samples=0)


def test_a_raised_or_lifted_budget_continues_the_run_in_the_phase_it_stopped_in(tmp_path):
    """A Table III row goes on as a run of its own: `fallrec-train --resume --budget-samples N|none` continues a run
    that spent its budget from its last checkpoint, inside the phase it stopped in, to the new budget or the
    phases' own ends; a lowered budget is refused before training; config.json keeps each budget it ran under."""
    run_recipe(load_recipe(str(TINY)).with_base(preset="mlp", max_samples=BUDGET), tmp_path, env_factory=probe_env,
               console=Console(quiet=True), progress=False)
    resume = ["--out", str(tmp_path), "--resume", "--budget-samples"]
    with pytest.raises(RecipeError, match="raised or lifted, not lowered"):
        _recipe_run(build_parser().parse_args([*resume, "500"]))
    raised = _recipe_run(build_parser().parse_args([*resume, str(5 * 64 + 4 * 128)]))
    assert raised.max_samples == 5 * 64 + 4 * 128 and raised.preset == "mlp" and raised.rebased
    console = Console(record=True, width=400)
    run_recipe(raised, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    text = console.export_text()
    assert "budget of 832 samples spent at 832 samples (iteration 9), phase 2" in text
    lines = [x for x in text.splitlines() if x.startswith("it ")]
    assert [int(x.split()[1]) for x in lines] == [8, 9] and all("phase 2/2 second" in x for x in lines)
    lifted = _recipe_run(build_parser().parse_args([*resume, "none"]))
    assert lifted.max_samples is None
    console = Console(record=True, width=400)
    run_recipe(lifted, tmp_path, resume=True, env_factory=probe_env, console=console, progress=False)
    assert [int(x.split()[1]) for x in progress_lines(console)] == [10, 11]  # phase 2 to its own cap, 5 + 6
    latest = read_checkpoint(tmp_path / "checkpoints" / "latest.pt", "fallrec-train")["recipe_phase"]
    assert latest["done"] and not latest["budget_spent"]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["recipe"]["max_samples"] is None
    assert [r["recipe"]["max_samples"] for r in config["recipe_revisions"]] == [BUDGET, 5 * 64 + 4 * 128]
    assert [r["iteration"] for r in config["recipe_revisions"]] == [7, 9]
    with pytest.raises(ValueError, match="pass it with --recipe"):
        _recipe_run(build_parser().parse_args(["--out", str(tmp_path / "p"), "--preset", "mlp", "--budget-samples",
                                               "1M"]))


def test_a_row_at_a_larger_budget_carries_on_its_run_at_a_smaller_one(tmp_path):
    """--extend-from: the full-budget row starts from the short-budget row's latest.pt (same recipe and seed, cut
    later) and trains only the iterations past it; its time counts from iteration 0; rows without such a run, or a
    budget that is not smaller, are refused before anything trains."""
    small = table3.Table3Cfg(budget_samples=BUDGET, recipe=str(TINY), rows=("ours",), out=tmp_path / "runs",
                             report_dir=tmp_path / "report", torch_compile=False, evaluate=False)
    table3.run(small, fake_env_factory, Console(quiet=True), progress=False)
    big = table3.Table3Cfg(**{**vars(small), "budget_samples": 2000, "extend_from": BUDGET})
    with pytest.raises(ValueError, match="row ours-seed1: no run with a checkpoint"):
        table3.run(table3.Table3Cfg(**{**vars(big), "rows": ("ours-seed1",)}), fake_env_factory,
                   Console(quiet=True), progress=False)
    with pytest.raises(ValueError, match="not a smaller budget"):
        table3.run(table3.Table3Cfg(**{**vars(big), "extend_from": 2000}), fake_env_factory, Console(quiet=True),
                   progress=False)
    console = Console(record=True, width=400)
    doc = table3.run(big, fake_env_factory, console, progress=False)
    assert [int(x.split()[1]) for x in progress_lines(console)] == [8, 9, 10, 11]  # phase 2 from 7 to its cap
    ours = {r["row"]: r for r in doc["rows"]}["ours"]
    assert ours["not_trained"] is None and (ours["samples"], ours["iterations"]) == (5 * 64 + 6 * 128, 11)
    home = tmp_path / "runs" / "2000" / "ours"
    status = json.loads((home / table3.STATUS_FILE).read_text())
    assert status["extended_from"] == str(tmp_path / "runs" / str(BUDGET) / "ours") and len(status["sessions"]) == 2
    assert status["sessions"][0]["note"] == f"at budget {BUDGET}" and status["state"] == "finished"
    config = json.loads((home / "config.json").read_text())
    assert config["recipe"]["max_samples"] == 2000
    assert [r["recipe"]["max_samples"] for r in config["recipe_revisions"]] == [BUDGET]
    assert table3.extend_row(big, table3.table_rows("cpu", ("ours",))[0], BUDGET) is None  # once only


def test_the_table3_campaign_trains_resumes_evaluates_and_reports(tmp_path):
    cfg = table3.Table3Cfg(budget_samples=BUDGET, recipe=str(TINY), rows=("ours", "ours-seed1", "host"),
                           out=tmp_path / "runs",
                           report_dir=tmp_path / "report", torch_compile=False, trials=2,
                           postures="supine,prone", eval_args=("--episode-s", "1", "--batch-size", "2"))
    quiet = Console(quiet=True)
    table3.run(table3.Table3Cfg(**{**vars(cfg), "evaluate": False, "rows": ("ours",)}), fake_env_factory, quiet,
               progress=False)
    with pytest.raises(FileExistsError, match="pass --resume"):
        table3.run(cfg, fake_env_factory, quiet, progress=False)
    doc = table3.run(table3.Table3Cfg(**{**vars(cfg), "resume": True}), fake_env_factory, quiet, progress=False)
    rows = {r["row"]: r for r in doc["rows"]}
    assert list(rows) == list(table3.ROWS)
    for name in ("ours", "ours-seed1", "host"):
        r = rows[name]
        assert r["not_trained"] is None and r["samples"] == 5 * 64 + 2 * 128 and r["iterations"] == 7
        assert r["train_wall_s"] > 0 and r["success"] is not None
        assert Path(r["run"]) == tmp_path / "runs" / str(BUDGET) / name
    status = json.loads((tmp_path / "runs" / str(BUDGET) / "ours" / table3.STATUS_FILE).read_text())
    assert len(status["sessions"]) == 1  # the resumed campaign skipped the finished row
    assert load_policy(rows["host"]["policy"]).metadata["preset"] == "tiny:second@cpu/host"
    assert rows["ours"]["vs_ours"] is None and rows["host"]["vs_ours"]["trials"] == 2
    # the replicate: ours' preset and recipe with the next training seed, paired with ours like any row
    seeds = {n: json.loads((tmp_path / "runs" / str(BUDGET) / n / "config.json").read_text())["run"]["seed"]
             for n in ("ours", "ours-seed1")}
    assert seeds == {"ours": 0, "ours-seed1": 1} and rows["ours-seed1"]["preset"] == rows["ours"]["preset"]
    assert rows["ours-seed1"]["vs_ours"]["trials"] == 2
    assert 0 <= rows["host"]["vs_ours"]["mcnemar_p"] <= 1
    assert rows["mlp"]["not_trained"] == "not started (not among --rows)"
    assert [c["source"] for c in doc["eval"]["checkpoints"]] == [rows[n]["policy"] for n in ("ours", "ours-seed1",
                                                                                              "host")]
    md = (tmp_path / "report" / f"table3_{BUDGET}.md").read_text()
    assert "starts supine,prone" in md and doc["eval"]["config"]["postures"] == ["supine", "prone"]
    assert "not trained: not started" in md and "McNemar p" in md and md.count("## fallrec-eval") == 1
    assert set(table3.PAPER_SUCCESS) == set(table3.ROWS)  # every row faces the paper's figure
    ours_line = next(x for x in md.splitlines() if x.startswith("| ours ("))
    assert ours_line.endswith("| 99.62±0.31 |") and "| 73.49±0.62 |" in md
    assert json.loads((tmp_path / "report" / f"table3_{BUDGET}.json").read_text())["schema"] == table3.SCHEMA
    page = (tmp_path / "report" / f"table3_{BUDGET}.html").read_text()
    assert "Table III at" in page and "plotly.min.js" in page and (tmp_path / "report" / "plotly.min.js").is_file()
    # A finished row's claim needs its policy.pt and table3_row.json only (git keeps no latest.pt of it).
    shutil.rmtree(tmp_path / "runs" / str(BUDGET) / "ours" / "checkpoints")
    again = table3.run(table3.Table3Cfg(**{**vars(cfg), "resume": True, "train": False, "evaluate": False}),
                       fake_env_factory, quiet, progress=False)
    ours = {r["row"]: r for r in again["rows"]}["ours"]
    assert ours["not_trained"] is None and (ours["samples"], ours["iterations"]) == (5 * 64 + 2 * 128, 7)


def test_rows_and_budgets_are_checked_before_training(tmp_path):
    assert parse_samples("50M") == 50_000_000 and parse_samples("2.5e7") == 25_000_000
    assert parse_samples("50_000") == 50_000
    with pytest.raises(ValueError, match="unknown Table III row 'bogus'"):
        table3.table_rows("cpu", ("ours", "bogus"))
    assert [r.preset for r in table3.table_rows("paper", ("ours", "no-cnn"))] == ["paper", "paper/no-cnn"]
    cfg = table3.Table3Cfg(budget_samples=10, recipe=str(TINY), rows=("ours",), out=tmp_path)
    with pytest.raises(ValueError, match="less than one iteration"):
        table3.run(cfg, fake_env_factory, Console(quiet=True), progress=False)
    assert table3.main(["--budget-samples", "100", "--rows", "nope", "--out", str(tmp_path)]) == 2


def test_a_cloning_recipe_records_once_per_recording_env_and_host_starts_fresh(tmp_path, monkeypatch):
    """With a recipe that clones the planner, rows whose recording envs agree (ours, experts2) share one recording;
    each fits its own clone; HoST's env cannot be recorded, so its row trains from fresh networks and says so."""
    from test_bc import synthetic_dataset

    from fallrec.training.rl import bc

    recipe = tmp_path / "tinybc.toml"
    # ... with the clone's start settings as recipes/bc.toml has them (here a one-iteration critic warm-up)
    text = TINY.read_text().replace('"env.episode_s" = 0.5 }', '"env.episode_s" = 0.5, '
                                    '"algo.actor_warmup_iterations" = 1, "algo.actor_normalizer_until" = 0 }')
    recipe.write_text(text + "\n[warm_start]\nrobots = 8\nseconds = 1.0\nepochs = 1\n")
    recorded = []

    def record(preset, robots, seconds, seed, hold_s, log=None):  # the planner's get-ups: synthetic here
        recorded.append(preset.name)
        return synthetic_dataset(preset, getups=robots)

    monkeypatch.setattr(bc, "record_dataset", record)
    cfg = table3.Table3Cfg(budget_samples=BUDGET, recipe=str(recipe), rows=("ours", "experts2", "host"),
                           out=tmp_path / "runs", report_dir=tmp_path / "report", torch_compile=False,
                           evaluate=False)
    table3.run(cfg, fake_env_factory, Console(quiet=True), progress=False)
    assert recorded == ["tinybc:first@cpu"]  # once, for ours and experts2
    budget = tmp_path / "runs" / str(BUDGET)
    assert len(list((budget / "getups").glob("*.npz"))) == 1
    for row in ("ours", "experts2"):
        clone = read_checkpoint(budget / row / "warm_start" / "bc.pt", "fallrec-train")
        assert clone["warm_start"]["method"] == "behaviour_cloning"
        latest = read_checkpoint(budget / row / "checkpoints" / "latest.pt", "fallrec-train")
        assert latest["warm_start"] == clone["warm_start"]
    host = json.loads((budget / "host" / table3.STATUS_FILE).read_text())
    assert host["state"] == "finished" and host["warm_start"].startswith("fresh networks: preset")
    assert not (budget / "host" / "warm_start").exists()
    host_recipe = json.loads((budget / "host" / "config.json").read_text())["recipe"]
    assert host_recipe["warm_start"] is None
    # a random actor is neither frozen nor left with unnormalized inputs: host drops what serves a clone only
    ours_algo = json.loads((budget / "ours" / "config.json").read_text())["run"]["preset"]["algo"]
    host_algo = json.loads((budget / "host" / "config.json").read_text())["run"]["preset"]["algo"]
    assert (ours_algo["actor_warmup_iterations"], ours_algo["actor_normalizer_until"]) == (1, 0)
    assert (host_algo["actor_warmup_iterations"], host_algo["actor_normalizer_until"]) == (0, None)
    assert not any(k in host_recipe["set"] for k in CLONE_START_FIELDS)
    md = table3.summary_markdown({"budget_samples": BUDGET, "recipe": str(recipe), "base": "cpu", "runs": "r",
                                  "trials": 0, "eval_seed": 0,
                                  "rows": [{**table3.row_facts(cfg, r, True), "success": None, "vs_ours": None}
                                           for r in table3.table_rows("cpu", cfg.rows)]})
    assert "- ours: a clone of the planner's get-ups" in md and "- host: fresh networks" in md


def test_a_killed_campaign_keeps_the_rows_session_time_and_resumes_it(tmp_path, monkeypatch, capsys):
    """`kill` (SIGTERM) mid-row: the row's status says running and holds the session's training time (the report's
    time column), and main exits 130 with a line that says how to go on."""
    import os
    import signal

    cfg_args = ["--budget-samples", str(BUDGET), "--recipe", str(TINY), "--rows", "ours", "--out", str(tmp_path),
                "--no-eval", "--no-compile"]

    def killed(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # as `kill PID` would, while the row trains
        raise AssertionError("SIGTERM did not stop the row")

    monkeypatch.setattr(table3, "run_recipe", killed)
    previous = signal.getsignal(signal.SIGTERM)
    try:
        assert table3.main(cfg_args) == 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert "--resume" in capsys.readouterr().out
    status = json.loads((tmp_path / str(BUDGET) / "ours" / table3.STATUS_FILE).read_text())
    assert status["state"] == "running" and len(status["sessions"]) == 1 and status["sessions"][0]["wall_s"] > 0


def test_a_finished_run_of_the_same_recipe_is_adopted_as_a_row_and_others_are_refused(tmp_path):
    """--adopt ours=DIR: a run of the campaign's recipe on the row's preset with the row's seed, finished, within the
    budget, becomes the row (evaluated from its own directory, its logged time as the row's); a run of another
    recipe or seed, an unfinished one, or a row that already has its own run is refused with the reason."""
    outside = tmp_path / "outside"
    run_recipe(load_recipe(str(TINY)), outside, env_factory=probe_env, console=Console(quiet=True), progress=False)
    logged = read_checkpoint(outside / "checkpoints" / "latest.pt", "fallrec-train")["compute"]["seconds"]
    (outside / "curves.csv").write_text("iteration,Perf/iteration_time,Perf/check_time\n1,1.5,\n2,2.0,0.25\n")
    cfg = table3.Table3Cfg(budget_samples=10_000, recipe=str(TINY), rows=("ours", "host"), out=tmp_path / "runs",
                           report_dir=tmp_path / "report", evaluate=False, adopt=(("ours", outside),))
    table3.run(table3.Table3Cfg(**{**vars(cfg), "rows": ("ours",)}), fake_env_factory, Console(quiet=True),
               progress=False)
    assert not (tmp_path / "runs" / "10000" / "ours" / "config.json").exists()  # nothing trained for it
    ours = table3.row_facts(cfg, table3.table_rows("cpu", ("ours",))[0], True)
    assert ours["not_trained"] is None and Path(ours["run"]) == outside and ours["adopted_from"] == str(outside)
    assert (ours["samples"], ours["iterations"], ours["train_wall_s"]) == (5 * 64 + 6 * 128, 11, logged)
    table3.adopt_row(cfg, table3.table_rows("cpu", ("ours",))[0], outside)  # again: a no-op
    # a run resumed from a checkpoint older than the compute count: its curves.csv instead
    older = {"compute": {"seconds": 9.0, "since_iteration": 5}}
    assert table3._logged_compute(outside, older)["wall_s"] == table3._logged_compute(outside, {})["wall_s"] == 3.75
    md = table3.summary_markdown({"budget_samples": 10_000, "recipe": str(TINY), "base": "cpu", "runs": "r",
                                  "trials": 0, "eval_seed": 0, "rows": [{**ours, "success": None, "vs_ours": None}]})
    assert f"- ours: `{outside}`" in md

    def refused(row: str, run: Path, match: str, **changes) -> None:
        c = table3.Table3Cfg(**{**vars(cfg), "out": tmp_path / "other", **changes})
        with pytest.raises(ValueError, match=match):
            table3.adopt_row(c, table3.table_rows("cpu", (row,))[0], run)

    refused("ours-seed1", outside, "trained with seed 0, the row's is 1")
    refused("host", outside, "not the row's recipe: preset: run has 'cpu', the row needs 'cpu/host'")
    refused("ours", outside, "over the budget", budget_samples=500)
    refused("ours", tmp_path / "nothing", "no config.json with a recipe")
    other = tmp_path / "other.toml"
    other.write_text(TINY.read_text().replace("iterations = 6", "iterations = 7"))
    refused("ours", outside, r"phases: run has .*'iterations': 6", recipe=str(other))
    cut = tmp_path / "cut"
    with pytest.raises(RuntimeError, match="power cut"):
        run_recipe(load_recipe(str(TINY)), cut, env_factory=crash_at_step(8 * 4 + 3), console=Console(quiet=True),
                   progress=False)
    refused("ours", cut, "has not finished its recipe")
    c = table3.Table3Cfg(**{**vars(cfg), "out": tmp_path / "own", "adopt": ()})
    table3.run(table3.Table3Cfg(**{**vars(c), "rows": ("ours",)}), fake_env_factory, Console(quiet=True),
               progress=False)
    with pytest.raises(ValueError, match="already holds that row's own run"):
        table3.adopt_row(c, table3.table_rows("cpu", ("ours",))[0], outside)
    assert table3.main(["--budget-samples", "100", "--adopt", "ours", "--out", str(tmp_path)]) == 2


def test_a_campaign_keeps_one_recipe(tmp_path):
    """campaign.json records the recipe, base and seed at the first start; a later call naming another recipe is
    refused before any row trains, one naming none goes on with the recorded recipe (whatever the default is by
    then), and a campaign from before campaign.json whose started row ran another recipe is refused."""
    cfg = table3.Table3Cfg(budget_samples=BUDGET, recipe=str(TINY), rows=("ours",), out=tmp_path / "runs",
                           report_dir=tmp_path / "report", evaluate=False)
    table3.run(cfg, fake_env_factory, Console(quiet=True), progress=False)
    campaign = json.loads((tmp_path / "runs" / str(BUDGET) / table3.CAMPAIGN_FILE).read_text())
    assert campaign["recipe"]["name"] == "tiny" and (campaign["base"], campaign["seed"]) == ("cpu", 0)
    other = tmp_path / "other.toml"
    other.write_text(TINY.read_text().replace("iterations = 6", "iterations = 7"))
    for changes, match in (({"recipe": str(other)}, "is a campaign of recipe 'tiny'"),
                           ({"seed": 3}, "seed: the campaign has 0, this call has 3")):
        with pytest.raises(ValueError, match=match):
            table3.run(table3.Table3Cfg(**{**vars(cfg), "resume": True, "rows": ("host",), **changes}),
                       fake_env_factory, Console(quiet=True), progress=False)
    assert not (tmp_path / "runs" / str(BUDGET) / "host").exists()
    unnamed = table3.Table3Cfg(**{**vars(cfg), "resume": True, "recipe": None})
    assert as_json(table3.campaign_recipe(unnamed).to_dict()) == campaign["recipe"]
    table3.check_campaign(unnamed, table3.table_rows("cpu"))  # no refusal: the campaign's own recipe
    fresh = table3.Table3Cfg(**{**vars(unnamed), "budget_samples": BUDGET + 1})
    assert table3.campaign_recipe(fresh).name == DEFAULT_RECIPE  # a new campaign: the default
    (tmp_path / "runs" / str(BUDGET) / table3.CAMPAIGN_FILE).unlink()  # as a campaign started before the file
    with pytest.raises(ValueError, match="row ours ran another recipe than 'other'"):
        table3.run(table3.Table3Cfg(**{**vars(cfg), "resume": True, "recipe": str(other)}), fake_env_factory,
                   Console(quiet=True), progress=False)
    table3.run(table3.Table3Cfg(**{**vars(cfg), "resume": True}), fake_env_factory, Console(quiet=True),
               progress=False)
    assert (tmp_path / "runs" / str(BUDGET) / table3.CAMPAIGN_FILE).is_file()  # written again from its rows
