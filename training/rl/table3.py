"""`python -m fallrec.training.rl.table3`: the paper's Table III as one campaign. Every row is trained by one recipe
on the row's preset at one sample budget, then all are evaluated by fallrec-eval on the same paired trials, into
one report.

    python -m fallrec.training.rl.table3 --budget-samples 50M            # train every row, then evaluate
    python -m fallrec.training.rl.table3 --budget-samples 50M --resume   # after a crash or kill -9
    python -m fallrec.training.rl.table3 --budget-samples 50M --resume --no-train --rows ours,host,mlp-wide

Rows train one after another, each its own recipe run in <out>/<budget>/<row>/: the recipe's phases on the row's
preset (Recipe.with_base; config.json records the recipe, the base it ran on and the budget), ended in whichever
phase before an iteration that would pass the budget (Recipe.max_samples), so every row stops at the same number
of samples (to within one iteration where a phase ends early on its probe condition). table3_row.json holds a
row's state and training time. `--resume` skips finished rows and resumes the current one. `--adopt ROW=DIR` takes
a finished run of the same recipe, preset and seed made outside the campaign (e.g. `fallrec-train --out runs/r`,
whose ours-row at the recipe's full budget it is) as a row instead of training it again. `--extend-from 16M`
starts a row that has no run at this budget from its run at the smaller one (the same recipe and seed, cut
later), so a full-budget row does not repeat the short budget's samples. fallrec-eval then runs
every trained row on the same trials, in a subprocess (rl never imports eval, tests/test_layout.py), and
<report-dir>/table3_<budget>.{md,json,html} holds each row's samples, training time, Table III metrics and its
paired difference to ours (McNemar's exact p, eval/metrics.py paired_success); a row not trained says why. The
page loads the plotly.min.js of its folder (assets/policy/eval/ has one).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as fallrec-train (train.py): before torch loads libgomp

import argparse  # noqa: E402
import csv
import dataclasses
import html
import json
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console

from fallrec.training.rl.policy_io import TRAIN_FORMAT, read_checkpoint
from fallrec.training.rl.presets import ABLATIONS, BASELINE_METHODS, BASES, actor_parameters, config_diff
from fallrec.training.rl.recipe import DEFAULT_RECIPE, Recipe, load_recipe, parse_samples, recipe_from_dict
from fallrec.training.rl.trainer import default_env_factory, default_num_threads, run_recipe
from fallrec.training.sim.robot import ASSETS_DIR

# Table III's rows, ours first: the paired reference. `ours-seed1` is not the paper's: ours again with the next
# training seed, so that the report shows how far two runs of one method land apart at its budget (at 16 M samples
# two runs of ours differed by 28 points: docs/training.md), the yardstick for every other row's difference.
REPLICATES = {"ours-seed1": 1}  # row -> training seed offset of a replicate of ours
ROWS = ("ours", "ours-seed1", "host", "mlp-wide", "mlp", "experts2", "experts4", "experts8", "no-height", "no-cnn",
        "no-aux", "no-phi", "no-adaptive")
# The paper's Table III success (%, mean ± s.d., 4000 trials each) for the row that matches ours; the paper gives no
# MLP size, so both MLP rows face its one "w/o MoE" figure.
PAPER_SUCCESS = {"ours": (99.62, 0.31), "ours-seed1": (99.62, 0.31),
                 "host": (73.49, 0.62), "mlp-wide": (80.17, 0.49), "mlp": (80.17, 0.49),
                 "experts2": (81.45, 0.35), "experts4": (92.17, 0.49), "experts8": (99.55, 0.35),
                 "no-height": (92.88, 0.52), "no-cnn": (94.71, 0.57), "no-aux": (95.46, 0.60),
                 "no-phi": (98.37, 0.55), "no-adaptive": (98.76, 0.58)}
SCHEMA = "fallrec-table3/1"
STATUS_FILE = "table3_row.json"
CAMPAIGN_FILE = "campaign.json"  # <budget>/campaign.json: the recipe, base and seed of every row (check_campaign)


@dataclass(frozen=True)
class Row:
    name: str
    preset: str        # the base, or "<base>/<variant>"
    section: str       # Table III's: Baselines or Ablations
    description: str
    seed_offset: int = 0  # added to the campaign's training seed (a replicate of ours)


def table_rows(base: str, names: tuple[str, ...] = ROWS) -> list[Row]:
    rows = []
    for name in names:
        if name == "ours":
            rows.append(Row(name, base, "Baselines", "the full method: 6 experts, every module"))
        elif name in REPLICATES:
            rows.append(Row(name, base, "Baselines", f"the full method again, training seed +{REPLICATES[name]}: "
                            "the spread of one run", REPLICATES[name]))
        elif name in BASELINE_METHODS or name in ABLATIONS:
            section, table = ("Baselines", BASELINE_METHODS) if name in BASELINE_METHODS else ("Ablations", ABLATIONS)
            rows.append(Row(name, f"{base}/{name}", section, table[name][0]))
        else:
            raise ValueError(f"unknown Table III row {name!r}; rows: {', '.join(ROWS)}")
    return rows


@dataclass
class Table3Cfg:
    budget_samples: int
    recipe: str | None = None  # None: the campaign's own (campaign.json), or DEFAULT_RECIPE for a new campaign
    base: str = "cpu"
    rows: tuple[str, ...] = ROWS
    out: Path = Path("runs/table3")
    report_dir: Path = ASSETS_DIR / "policy" / "eval"
    resume: bool = False
    train: bool = True
    evaluate: bool = True
    seed: int = 0
    device: str = "cpu"
    torch_compile: bool = False  # fallrec-train's default (docs/training.md, Compile)
    trials: int = 4000
    eval_seed: int = 0
    postures: str = "supine,prone,left,right"  # the starts evaluated: the paper's four, as the shipped flat.md
    eval_args: tuple[str, ...] = ()   # more fallrec-eval flags, e.g. ("--slope-deg", "15")
    adopt: tuple[tuple[str, Path], ...] = ()  # (row, finished run directory): adopt_row instead of training it
    extend_from: int | None = None  # a smaller budget whose rows' runs this budget's rows carry on (extend_row)

    @property
    def budget_dir(self) -> Path:
        return self.out / str(self.budget_samples)

    def row_dir(self, row: Row) -> Path:
        """Where the campaign keeps a row: its table3_row.json, and its run unless the row adopted one."""
        return self.budget_dir / row.name

    def status(self, row: Row) -> dict:
        """The row's table3_row.json ({} before the row starts)."""
        return _read_json(self.row_dir(row) / STATUS_FILE)

    def write_status(self, row: Row, status: dict) -> None:
        _write_json(self.row_dir(row) / STATUS_FILE, status)

    def run_dir(self, row: Row, status: dict | None = None) -> Path:
        """The row's recipe run: its own directory, or the run it adopted (adopt_row); `status` if already read."""
        adopted = (self.status(row) if status is None else status).get("adopted_from")
        return Path(adopted) if adopted else self.row_dir(row)


# --------------------------------------------------------------------------------------------------- training


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)


def campaign_recipe(cfg: Table3Cfg) -> Recipe:
    """The recipe every row runs: cfg.recipe's file; when none is named, the one the campaign recorded at its
    first start (campaign.json), so that a campaign goes on as it began after the default recipe changed."""
    if cfg.recipe is None:
        saved = _read_json(cfg.budget_dir / CAMPAIGN_FILE).get("recipe")
        if saved is not None:
            return recipe_from_dict(saved, saved["name"])
    return load_recipe(cfg.recipe or DEFAULT_RECIPE)


def campaign_row_recipe(cfg: Table3Cfg, row: Row) -> Recipe:
    """The campaign's recipe on the row's preset with the budget: what a row starts with."""
    recipe = campaign_recipe(cfg).with_base(preset=row.preset, max_samples=cfg.budget_samples)
    if recipe.warm_start is not None and warm_start_refusal(recipe) is not None:
        recipe = recipe.from_fresh_networks()  # HoST: its own method, from fresh networks
    return recipe


def row_recipe(cfg: Table3Cfg, row: Row) -> Recipe:
    """The recipe a row trains with: a started run's own (its config.json), checked against the row; else the
    campaign's (campaign_row_recipe). A run extended from a smaller budget (extend_row) goes on with its budget
    raised to this one."""
    status = cfg.status(row)
    run = cfg.run_dir(row, status)
    saved = _read_json(run / "config.json").get("recipe")
    if saved is None:
        return campaign_row_recipe(cfg, row)
    recipe = recipe_from_dict(saved, saved["name"])
    if run != cfg.row_dir(row):  # an adopted run: its recipe was checked by adopt_row
        return recipe
    extended = status.get("extended_from")
    if extended and recipe.max_samples is not None and recipe.max_samples < cfg.budget_samples:
        recipe = recipe.with_budget(cfg.budget_samples)  # recorded under the run's recipe_revisions
    if (recipe.preset, recipe.max_samples) != (row.preset, cfg.budget_samples):
        raise ValueError(f"{run} trains {recipe.preset} to {recipe.max_samples} samples, not "
                         f"{row.preset} to {cfg.budget_samples}")
    return recipe


def _comparable(recipe: dict) -> dict:
    """A recipe as runs are compared: without its description (words, not settings)."""
    return {k: v for k, v in recipe.items() if k != "description"}


def _same_recipe(saved: dict, wanted: Recipe) -> list[str]:
    """Where a run's recipe differs from the one a row trains with; the description, the budget and the `rebased`
    flag aside (a run on its recipe's own base is not rebased; a run whose samples stay within the budget was never
    cut by it)."""
    def comparable(data: dict) -> dict:
        return {k: v for k, v in _comparable(recipe_from_dict(data, data["name"]).to_dict()).items()
                if k not in ("max_samples", "rebased")}

    return config_diff(comparable(saved), comparable(wanted.to_dict()), labels=("run has", "the row needs"))


def adopt_row(cfg: Table3Cfg, row: Row, run: Path) -> dict:
    """Take `run`, a finished recipe run made outside the campaign, as `row`: it must run the recipe the row would
    (campaign recipe on the row's preset), with the row's seed, have finished its last phase (policy.pt written),
    and stay within the budget, so that training the row here would repeat it. table3_row.json then points at the
    run (cfg.run_dir) and holds its samples and training time: the iterations' and checks' wall time it logged
    (_logged_compute; the warm start's recording and fitting are not in it, ~7 min for `bc`). Refused with a
    ValueError otherwise; adopting the same run again is a no-op."""
    home, run = cfg.row_dir(row), Path(run)
    status = cfg.status(row)
    if status.get("adopted_from") == str(run):
        return status
    if status or (home / "config.json").is_file():
        raise ValueError(f"--adopt {row.name}={run}: {home} already holds that row's own run")
    config = _read_json(run / "config.json")
    if "recipe" not in config:
        raise ValueError(f"--adopt {row.name}={run}: no recipe run there (no config.json with a recipe)")
    wanted = campaign_row_recipe(cfg, row)
    differences = _same_recipe(config["recipe"], wanted)
    seed, row_seed = config.get("run", {}).get("seed"), cfg.seed + row.seed_offset
    if differences:
        raise ValueError(f"--adopt {row.name}={run}: not the row's recipe: {'; '.join(differences)}")
    if seed != row_seed:
        raise ValueError(f"--adopt {row.name}={run}: trained with seed {seed}, the row's is {row_seed}")
    latest = run / "checkpoints" / "latest.pt"
    final = read_checkpoint(latest, TRAIN_FORMAT) if latest.is_file() else {}
    phase = final.get("recipe_phase") or {}
    finished = (phase.get("done") and phase.get("index") == len(wanted.phases) - 1) or phase.get("budget_spent")
    if not (finished and (run / "policy.pt").is_file()):
        raise ValueError(f"--adopt {row.name}={run}: the run has not finished its recipe (its latest.pt is in phase "
                         f"{phase.get('name')!r}, or policy.pt is missing)")
    if final["total_samples"] > cfg.budget_samples:
        raise ValueError(f"--adopt {row.name}={run}: {final['total_samples']} samples, over the budget "
                         f"{cfg.budget_samples}")
    status = {"row": row.name, "preset": row.preset, "recipe": wanted.name, "budget_samples": cfg.budget_samples,
              "state": "finished", "error": None, "adopted_from": str(run),
              "warm_start": _warm_start_note(cfg, wanted), "samples": final["total_samples"],
              "iterations": final["iteration"], "recipe_revisions": len(config.get("recipe_revisions", [])),
              "sessions": [_logged_compute(run, final)]}
    home.mkdir(parents=True, exist_ok=True)
    cfg.write_status(row, status)
    return status


def extend_row(cfg: Table3Cfg, row: Row, source_budget: int) -> dict | None:
    """Start `row` at this budget from its own run at a smaller one: a row at budget B is the recipe cut at B,
    so the row at this budget is the same run carried on. The smaller budget's run must be the campaign's recipe
    with the row's seed and have spent its budget; its config.json, latest.pt, warm start and TensorBoard logs
    are copied into this budget's row directory, and row_recipe then raises its budget (the run's config.json
    keeps the smaller one under recipe_revisions). table3_row.json starts with the smaller row's sessions, so the
    row's training time counts from iteration 0. None when the row already has a run at this budget (extended or
    its own) or adopted one; a ValueError names what is missing or different."""
    home = cfg.row_dir(row)
    if cfg.status(row) or (home / "config.json").is_file():
        return None
    if source_budget >= cfg.budget_samples:
        raise ValueError(f"--extend-from {source_budget}: not a smaller budget than {cfg.budget_samples}")
    source_cfg = dataclasses.replace(cfg, budget_samples=source_budget)
    src = source_cfg.row_dir(row)
    where = f"--extend-from {source_budget}: row {row.name}"
    latest = src / "checkpoints" / "latest.pt"
    config = _read_json(src / "config.json")
    if "recipe" not in config or not latest.is_file():
        raise ValueError(f"{where}: no run with a checkpoint in {src} (config.json and checkpoints/latest.pt; a "
                         "finished row keeps only its policy.pt in git)")
    differences = _same_recipe(config["recipe"], campaign_row_recipe(cfg, row))
    if differences:
        raise ValueError(f"{where}: {src} ran another recipe: {'; '.join(differences)}")
    if config["run"]["seed"] != cfg.seed + row.seed_offset:
        raise ValueError(f"{where}: {src} trained with seed {config['run']['seed']}, the row's is "
                         f"{cfg.seed + row.seed_offset}")
    phase = read_checkpoint(latest, TRAIN_FORMAT).get("recipe_phase") or {}
    if not phase.get("budget_spent"):
        raise ValueError(f"{where}: {src} has not spent its budget (its latest.pt is in phase {phase.get('name')!r}"
                         f"): finish it first (--budget-samples {source_budget} --resume)")
    (home / "checkpoints").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "config.json", home / "config.json")
    shutil.copyfile(latest, home / "checkpoints" / "latest.pt")
    for folder in ("warm_start", "tb"):
        if (src / folder).is_dir():
            shutil.copytree(src / folder, home / folder, dirs_exist_ok=True)
    source = source_cfg.status(row)
    status = {"row": row.name, "preset": row.preset, "recipe": config["recipe"]["name"],
              "budget_samples": cfg.budget_samples, "state": "extended", "error": None,
              "warm_start": source.get("warm_start"), "extended_from": str(src),
              "sessions": [{**s, "note": f"at budget {source_budget}" + (f": {s['note']}" if s.get("note") else "")}
                           for s in source.get("sessions", [])]}
    cfg.write_status(row, status)
    return status


def _logged_compute(run: Path, final: dict) -> dict:
    """The training time a run logged, as a table3_row.json session: the iterations' and checks' wall time, from
    its last checkpoint where that counts from iteration 0 (Trainer.compute_s), else summed from its curves.csv
    (as training_curves writes it from TensorBoard); 0 where it has neither."""
    compute = final.get("compute") or {}
    if compute.get("since_iteration") == 0:
        return {"wall_s": compute["seconds"], "cpu_s": None, "source": "the run's checkpoint (compute)"}
    path, seconds = run / "curves.csv", 0.0
    if path.is_file():
        with path.open() as f:
            seconds = sum(float(r.get(k) or 0.0) for r in csv.DictReader(f)
                          for k in ("Perf/iteration_time", "Perf/check_time"))
    return {"wall_s": seconds, "cpu_s": None, "source": "the run's curves.csv: Perf/iteration_time + Perf/check_time"}


def warm_start_refusal(recipe: Recipe) -> str | None:
    """Why a row's preset cannot start from a clone of the planner (bc.clone_refusal), or None."""
    from fallrec.training.rl import bc  # the planner loads only for campaigns whose recipe clones

    return bc.clone_refusal(recipe.phase_preset(0))


def share_recording(cfg: Table3Cfg, recipe: Recipe, run: Path, console: Console) -> None:
    """Rows whose recording envs agree (bc.recording_key) clone the same planner get-ups: record them once into
    <budget>/getups/<key>.npz and put a copy where the row's recipe run looks for its recording
    (<run>/warm_start/getups.npz, trainer.recipe_warm_start), which then only fits the row's clone."""
    from fallrec.training.rl import bc

    target = run / "warm_start" / "getups.npz"
    if recipe.warm_start is None or target.is_file() or (run / "warm_start" / "bc.pt").is_file():
        return
    ws, preset = recipe.warm_start, recipe.phase_preset(0)
    shared = cfg.budget_dir / "getups" / f"{bc.recording_key(preset, ws.robots, ws.seconds, cfg.seed, ws.hold_s)}.npz"
    if not shared.is_file():
        shared.parent.mkdir(parents=True, exist_ok=True)
        console.print(f"table3: recording {ws.robots} planner get-ups for the rows of this recording env -> {shared}")
        bc.record_dataset(preset, ws.robots, ws.seconds, cfg.seed, ws.hold_s, log=console.print).save(shared)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.copyfile(shared, tmp)
    os.replace(tmp, target)


def train_row(cfg: Table3Cfg, row: Row, env_factory: Callable, console: Console, progress: bool) -> bool:
    """Train one row (or go on with it); True once it is finished. A failure is recorded, not raised."""
    status = cfg.status(row)
    run = cfg.run_dir(row, status)
    if status.get("state") == "finished" and (run / "policy.pt").is_file():
        adopted = " (adopted)" if status.get("adopted_from") else ""
        console.print(f"table3: {row.name} is trained ({run}{adopted})")
        return True
    recipe = row_recipe(cfg, row)
    run.mkdir(parents=True, exist_ok=True)
    status.update(row=row.name, preset=row.preset, recipe=recipe.name, budget_samples=cfg.budget_samples,
                  state="running", error=None, warm_start=_warm_start_note(cfg, recipe))
    sessions = status.setdefault("sessions", [])
    cfg.write_status(row, status)
    console.print(f"[bold]table3[/bold]: {row.name} ({row.preset}), recipe {recipe.name}, budget "
                  f"{cfg.budget_samples} samples, out {run}")
    start, cpu_start = time.perf_counter(), time.process_time()
    try:
        if not (run / "config.json").is_file():
            share_recording(cfg, recipe, run, console)
        run_recipe(recipe, run, cfg.seed + row.seed_offset, cfg.device, resume=(run / "config.json").is_file(),
                   env_factory=env_factory, console=console, progress=progress, torch_compile=cfg.torch_compile)
        final = read_checkpoint(run / "checkpoints" / "latest.pt", TRAIN_FORMAT)
        # kept here too, so that a finished row's claim needs only its policy.pt and this file (runs/table3 keeps
        # the latest.pt of an unfinished row only)
        status.update(state="finished", samples=final.get("total_samples"), iterations=final.get("iteration"))
    except Exception as err:  # the campaign goes on with the next row; the report says why this one is missing
        status.update(state="failed", error=f"{type(err).__name__}: {err}")
        console.print(f"[red]table3: {row.name} failed:[/red] {status['error']}")
    finally:
        sessions.append({"wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu_start})
        cfg.write_status(row, status)
    return status["state"] == "finished"


def _warm_start_note(cfg: Table3Cfg, recipe: Recipe) -> str | None:
    """What a row started from, when the campaign's recipe clones the planner (None when it does not)."""
    campaign = campaign_recipe(cfg)
    if campaign.warm_start is None:
        return None
    if recipe.warm_start is not None:
        return "a clone of the planner's get-ups"
    return f"fresh networks: {warm_start_refusal(campaign.with_base(preset=recipe.preset))}"


def row_facts(cfg: Table3Cfg, row: Row, selected: bool) -> dict:
    """What the report says about a row's training: samples, iterations, time, actor size, or why it is missing."""
    status = cfg.status(row)
    run = cfg.run_dir(row, status)
    latest = run / "checkpoints" / "latest.pt"
    ckpt = read_checkpoint(latest, TRAIN_FORMAT) if latest.is_file() else {}
    facts = {"row": row.name, "preset": row.preset, "section": row.section, "description": row.description,
             "run": str(run), "samples": ckpt.get("total_samples", status.get("samples")),
             "iterations": ckpt.get("iteration", status.get("iterations")),
             "train_wall_s": sum(s["wall_s"] for s in status.get("sessions", [])),
             "train_cpu_s": sum(s.get("cpu_s") or 0.0 for s in status.get("sessions", [])),
             "warm_start": status.get("warm_start"), "adopted_from": status.get("adopted_from")}
    trained = status.get("state") == "finished" and (run / "policy.pt").is_file()
    if trained:
        recipe = row_recipe(cfg, row)
        facts["actor_parameters"] = actor_parameters(recipe.phase_preset(len(recipe.phases) - 1).policy)
    if trained:
        facts["not_trained"] = None
    elif status.get("state") == "failed":
        facts["not_trained"] = f"training failed: {status['error']}"
    elif (run / "config.json").is_file():
        facts["not_trained"] = (f"unfinished at {facts['samples'] or 0} samples (killed, or started before): "
                                "continue it with --resume")
    else:
        facts["not_trained"] = "not started" + ("" if selected else " (not among --rows)")
    return facts


# ------------------------------------------------------------------------------------------------- evaluation


def run_fallrec_eval(cfg: Table3Cfg, policies: list[Path], work: Path) -> dict:
    """fallrec-eval on the policies (same trials for each, the first the paired reference); its JSON report."""
    work.mkdir(parents=True, exist_ok=True)
    outputs = {flag: work / f"eval.{ext}" for flag, ext in (("--json", "json"), ("--report", "md"),
                                                              ("--figure", "html"))}
    cmd = [sys.executable, "-m", "fallrec.training.eval.evaluate", "--checkpoint", *map(str, policies),
           "--trials", str(cfg.trials), "--seed", str(cfg.eval_seed), "--postures", cfg.postures, *cfg.eval_args]
    for flag, path in outputs.items():
        cmd += [flag, str(path)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return json.loads(outputs["--json"].read_text())


def _paired(report: dict, source: str, reference: str) -> dict | None:
    names = {c["source"]: c["name"] for c in report["checkpoints"]}
    for p in report.get("paired") or []:
        if p["reference"] == names.get(reference) and p["other"] == names.get(source):
            return p
    return None


def attach_eval(rows: list[dict], report: dict | None, ours_source: str | None) -> None:
    """Each trained row's eval entry: its success and its pairing with ours (None where there is no ours)."""
    by_source = {c["source"]: c for c in report["checkpoints"]} if report else {}
    for r in rows:
        c = by_source.get(r.get("policy", ""))
        r["eval_name"] = c["name"] if c else None
        r["success"] = c["overall"]["success"] if c else None
        r["vs_ours"] = (_paired(report, r["policy"], ours_source) if c and ours_source
                        and r["policy"] != ours_source else None)


# ----------------------------------------------------------------------------------------------------- report


def _cells(r: dict) -> list[str]:
    def num(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    label = f"{r['row']} ({r['description']})"
    paper = PAPER_SUCCESS.get(r["row"])
    paper = "-" if paper is None else f"{paper[0]:.2f}±{paper[1]:.2f}"
    if r["not_trained"]:
        return [label, r["preset"], f"not trained: {r['not_trained']}", "", "", "", "", "", "", paper]
    s, p = r["success"], r["vs_ours"]
    success = "-" if s is None or s.get("mean") is None else f"{s['mean']:.2f}±{num(s.get('spread'), '.2f')}"
    diff = "-" if p is None else f"{p['difference']:+.2f} ± {num(p['spread'], '.2f')}"
    return [label, r["preset"], f"{r['samples']:,}", str(r["iterations"]), f"{r['train_wall_s'] / 3600:.2f}",
            f"{r['actor_parameters']:,}", success, diff, "-" if p is None else f"{p['mcnemar_p']:.3g}", paper]


HEADER = ["Row", "Preset", "Samples", "Iterations", "Training (h, wall)", "Actor parameters", "Success (%)",
          "vs ours (points)", "McNemar p", "Paper: success (%)"]


def summary_markdown(doc: dict) -> str:
    rows = [_cells(r) for r in doc["rows"]]
    lines = [f"# Table III at {doc['budget_samples']:,} samples per row", "",
             f"Recipe `{doc['recipe']}` on each row's preset (base `{doc['base']}`), one run per row in "
             f"`{doc['runs']}`, each ended before an iteration that would pass the budget; the trained rows "
             f"evaluated together by fallrec-eval on the same {doc['trials']} trials (seed {doc['eval_seed']}, "
             f"starts {doc.get('postures', 'fallrec-eval default')}). "
             "vs ours: the row's success minus ours on the same trials, ± its standard error over trials; p: "
             "McNemar's exact test on the trials only one of the two succeeded in. Paper: the matching row of the "
             "paper's Table III (its full training, 4000 trials; its MLP's size is not given). fallrec-eval's "
             "sections below "
             "name each row by its policy's preset, `<recipe>:<phase>@<row preset>`.", "",
             "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    adopted = [f"- {r['row']}: `{r['adopted_from']}`" for r in doc["rows"] if r.get("adopted_from")]
    if adopted:
        lines += ["", "Rows adopted from a run of the same recipe, preset and seed made outside the campaign "
                  "(`--adopt`); their training time is the iterations' and checks' wall time that run logged, "
                  "without the warm start's recording and fitting:", "", *adopted]
    starts = [f"- {r['row']}: {r['warm_start']}" for r in doc["rows"] if r.get("warm_start")]
    if starts:
        lines += ["", "The recipe starts from a clone of the planner's get-ups (recorded once per recording env); "
                  "what each row started from:", "", *starts]
    return "\n".join(lines) + "\n"


def summary_html(doc: dict) -> str:
    def row(tag: str, cells: list[str]) -> str:
        return "<tr>" + "".join(f"<{tag} style='padding:2px 8px;text-align:left;border-bottom:1px solid #ddd'>"
                                f"{html.escape(c)}</{tag}>" for c in cells) + "</tr>"

    text = summary_markdown(doc).split("\n")[2]
    return (f"<h2>Table III at {doc['budget_samples']:,} samples per row</h2><p>{html.escape(text)}</p>"
            "<table style='border-collapse:collapse'>" + row("th", HEADER)
            + "".join(row("td", _cells(r)) for r in doc["rows"]) + "</table>")


def write_report(cfg: Table3Cfg, doc: dict, work: Path | None) -> Path:
    """table3_<budget>.md / .json (and .html with fallrec-eval's figures) in the report folder."""
    out = cfg.report_dir / f"table3_{cfg.budget_samples}"
    out.parent.mkdir(parents=True, exist_ok=True)
    md = summary_markdown(doc)
    if work is not None:
        eval_md = (work / "eval.md").read_text()
        md += "\n" + "\n".join("#" + line if line.startswith("#") else line for line in eval_md.splitlines()) + "\n"
        page = (work / "eval.html").read_text()
        body = page.index(">", page.index("<body")) + 1
        out.with_suffix(".html").write_text(page[:body] + summary_html(doc) + page[body:])
        js = out.parent / "plotly.min.js"
        if not js.exists():
            shutil.copyfile(work / "plotly.min.js", js)
    out.with_suffix(".md").write_text(md)
    _write_json(out.with_suffix(".json"), doc)
    return out.with_suffix(".md")


# -------------------------------------------------------------------------------------------------------- run


def check_campaign(cfg: Table3Cfg, rows: list[Row]) -> None:
    """One campaign, one recipe: <budget>/campaign.json records the recipe (and base) its rows run, written at its
    first start; a later call naming another recipe is refused before any row trains (one naming none goes on
    with the recorded one, campaign_recipe), as is one whose started rows already ran another (a campaign from
    before campaign.json)."""
    path = cfg.budget_dir / CAMPAIGN_FILE
    recipe = campaign_recipe(cfg)
    mine = {"recipe": recipe.to_dict(), "base": cfg.base, "seed": cfg.seed}
    fix = "pass the campaign's --recipe, --base and --seed, or another --out / --budget-samples"
    if path.is_file():
        saved = _read_json(path)
        diff = config_diff({**saved, "recipe": _comparable(saved["recipe"])}, {**mine, "recipe": _comparable(
            mine["recipe"])}, labels=("the campaign has", "this call has"))
        if diff:
            raise ValueError(f"{cfg.budget_dir} is a campaign of recipe {saved['recipe']['name']!r} on "
                             f"{saved['base']!r}: {'; '.join(diff)}; {fix}")
        return
    for row in rows:
        saved = _read_json(cfg.run_dir(row) / "config.json").get("recipe")
        diff = _same_recipe(saved, campaign_row_recipe(cfg, row)) if saved is not None else []
        if diff:
            raise ValueError(f"{cfg.budget_dir}: row {row.name} ran another recipe than {recipe.name!r}: "
                             f"{'; '.join(diff)}; {fix}")
    cfg.budget_dir.mkdir(parents=True, exist_ok=True)
    _write_json(path, mine)


def run(cfg: Table3Cfg, env_factory: Callable = default_env_factory, console: Console | None = None,
        progress: bool = True) -> dict:
    """Train the selected rows (unless cfg.train is off), evaluate every trained row, write the report."""
    console = console or Console()
    every, selected = table_rows(cfg.base), table_rows(cfg.base, cfg.rows)
    check_campaign(cfg, every)
    by_name = {r.name: r for r in every}
    for name, path in cfg.adopt:
        if name not in by_name:
            raise ValueError(f"--adopt {name}={path}: unknown Table III row; rows: {', '.join(ROWS)}")
        adopt_row(cfg, by_name[name], path)
        console.print(f"table3: {name} is the run {path} (adopted)")
    if cfg.train:
        started = [r.name for r in selected if (cfg.row_dir(r) / "config.json").is_file()]
        if started and not cfg.resume:
            raise FileExistsError(f"{cfg.budget_dir} already holds rows {started}: pass --resume")
        if cfg.extend_from is not None:
            for row in selected:  # extend_row leaves a row alone that has a run here, or adopted one
                if extend_row(cfg, row, cfg.extend_from) is not None:
                    console.print(f"table3: {row.name} carries on its run at {cfg.extend_from} samples "
                                  f"({cfg.row_dir(row)})")
        for row in selected:
            if cfg.status(row).get("adopted_from"):
                continue
            need = row_recipe(cfg, row).iteration_samples(0)
            if cfg.budget_samples < need:
                raise ValueError(f"--budget-samples {cfg.budget_samples} is less than one iteration of row "
                                 f"{row.name} ({need} samples)")
        for row in selected:
            train_row(cfg, row, env_factory, console, progress)
    chosen = {r.name for r in selected}
    rows = [row_facts(cfg, r, r.name in chosen) for r in every]
    for r in rows:
        r["policy"] = None if r["not_trained"] else str(Path(r["run"]) / "policy.pt")
    trained = [r["policy"] for r in rows if r["policy"]]
    report, work = None, None
    if cfg.evaluate and trained:
        work = cfg.budget_dir / "eval"
        console.print(f"[bold]table3[/bold]: fallrec-eval on {len(trained)} rows, {cfg.trials} trials each")
        report = run_fallrec_eval(cfg, [Path(p) for p in trained], work)
    ours = rows[0]["policy"] if rows[0]["row"] == "ours" else None
    attach_eval(rows, report, ours)
    doc = {"schema": SCHEMA, "budget_samples": cfg.budget_samples, "recipe": campaign_recipe(cfg).name,
           "base": cfg.base,
           "runs": str(cfg.budget_dir), "trials": cfg.trials, "eval_seed": cfg.eval_seed, "postures": cfg.postures,
           "eval_args": list(cfg.eval_args), "rows": rows, "eval": report}
    path = write_report(cfg, doc, work)
    console.print(f"table3: report {path} (.json, .html)")
    return doc


def parse_adopt(text: str) -> tuple[str, Path]:
    row, sep, path = text.partition("=")
    if not sep or not row.strip() or not path.strip():
        raise ValueError(f"--adopt takes ROW=DIR (e.g. ours=runs/r), got {text!r}")
    return row.strip(), Path(path.strip())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fallrec.training.rl.table3",
                                description="Table III as one campaign: every row trained by one recipe at one "
                                            "sample budget, row by row, then evaluated on the same paired trials "
                                            "into one report.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--budget-samples", type=parse_samples, required=True,
                   help="samples every row trains for, e.g. 50M (the recipe's phases are cut there)")
    p.add_argument("--recipe", default=None,
                   help="the recipe every row runs (a name or a .toml path); default: the one the campaign "
                        f"recorded at its first start (<out>/<budget>/{CAMPAIGN_FILE}), for a new one "
                        f"{DEFAULT_RECIPE!r}")
    p.add_argument("--base", default="cpu", choices=sorted(BASES), help="base preset of every row")
    p.add_argument("--rows", default=",".join(ROWS), help="comma-separated rows to train (all are reported)")
    p.add_argument("--out", type=Path, default=Path("runs/table3"), help="runs go to OUT/<budget>/<row>/")
    p.add_argument("--report-dir", type=Path, default=Table3Cfg.report_dir, help="where table3_<budget>.* go")
    p.add_argument("--resume", action="store_true", help="skip finished rows, continue the unfinished one")
    p.add_argument("--train", action=argparse.BooleanOptionalAction, default=True, help="train the rows first")
    p.add_argument("--eval", action=argparse.BooleanOptionalAction, default=True, help="evaluate trained rows")
    p.add_argument("--seed", type=int, default=0, help="training seed of every row")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="learner device")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: all cores)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                   help="torch.compile updates (off by default, as fallrec-train)")
    p.add_argument("--trials", type=int, default=4000, help="fallrec-eval trials per row")
    p.add_argument("--postures", default=Table3Cfg.postures, help="fallrec-eval's start postures for every row")
    p.add_argument("--eval-seed", type=int, default=0, help="fallrec-eval seed (the same trials for every row)")
    p.add_argument("--adopt", action="append", default=[], metavar="ROW=DIR",
                   help="take a finished run of the campaign's recipe with the row's preset and seed (e.g. "
                        "ours=runs/r from `fallrec-train --out runs/r`) as that row instead of training it (repeat)")
    p.add_argument("--extend-from", type=parse_samples, default=None, metavar="BUDGET",
                   help="start each selected row that has no run at this budget from its run at the smaller BUDGET "
                        "(e.g. 16M; its latest.pt must be there): the same recipe and seed, carried on")
    p.add_argument("--eval-arg", dest="eval_args", action="append", default=[], metavar="ARG",
                   help="another fallrec-eval argument, one token each (repeat): --eval-arg=--slope-deg --eval-arg=15")
    return p


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # unwinds through train_row's `finally`, which records the session


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console()
    try:
        cfg = Table3Cfg(budget_samples=args.budget_samples, recipe=args.recipe, base=args.base,
                        rows=tuple(r.strip() for r in args.rows.split(",") if r.strip()), out=args.out,
                        report_dir=args.report_dir, resume=args.resume, train=args.train, evaluate=args.eval,
                        seed=args.seed, device=args.device, torch_compile=args.compile, trials=args.trials,
                        eval_seed=args.eval_seed, postures=args.postures, eval_args=tuple(args.eval_args),
                        adopt=tuple(parse_adopt(a) for a in args.adopt), extend_from=args.extend_from)
        table_rows(cfg.base, cfg.rows)  # unknown rows fail here
        import torch

        torch.set_num_threads(args.threads or default_num_threads())
        torch.set_flush_denormal(True)
        signal.signal(signal.SIGTERM, _interrupt)  # `kill`: the row's status and training time are written first
        doc = run(cfg, console=console)
    except KeyboardInterrupt:
        console.print("table3: stopped; the rows so far are kept, `--resume` goes on with them")
        return 130
    except (ValueError, FileExistsError) as err:
        console.print(f"[red]error:[/red] {err}")
        return 2
    except subprocess.CalledProcessError as err:
        console.print(f"[red]error:[/red] fallrec-eval failed ({err.returncode}): {' '.join(err.cmd)}")
        return 1
    failed = [r["row"] for r in doc["rows"] if r["row"] in cfg.rows and r["not_trained"]]
    return 1 if failed and cfg.train else 0


if __name__ == "__main__":
    sys.exit(main())
