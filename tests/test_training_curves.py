import pytest
from torch.utils.tensorboard import SummaryWriter

from fallrec.training.eval.training_curves import main, read_curves


def test_curves_figure_from_a_run_directory(tmp_path):
    w = SummaryWriter(str(tmp_path / "tb"))
    for it in range(1, 6):
        w.add_scalar("Train/success_rate", it / 10, it)
        w.add_scalar("Train/mean_reward", float(it), it)
    w.close()
    curves = read_curves(tmp_path)
    assert [round(v, 6) for _, v in curves["Train/success_rate"]] == [0.1, 0.2, 0.3, 0.4, 0.5]
    out = tmp_path / "curves.html"
    main([str(tmp_path), "--out", str(out)])
    assert out.stat().st_size > 1000 and "samples (millions)" in out.read_text()


def test_curves_table_carries_a_run_to_a_machine_without_its_events(tmp_path):
    """A handed-over run commits curves.csv, not its TensorBoard events: a resumed run on a fresh machine (new
    events from iteration 6 on) still draws iterations 1-5 from the table, and newer events win."""
    import shutil

    old = tmp_path / "old"
    w = SummaryWriter(str(old / "tb"))
    for it in range(1, 6):
        w.add_scalar("Train/unassisted_success", it / 100, it)
        w.add_scalar("Policy/mean_std", 0.5, it)
    w.close()
    table = tmp_path / "run" / "curves.csv"
    table.parent.mkdir()
    main([str(old), "--out", str(tmp_path / "a.html"), "--csv", str(table)])
    w = SummaryWriter(str(tmp_path / "run" / "tb"))
    for it in range(5, 8):
        w.add_scalar("Train/unassisted_success", 0.5, it)
    w.close()
    shutil.rmtree(old)
    curves = read_curves(tmp_path / "run")
    assert [(s, round(v, 6)) for s, v in curves["Train/unassisted_success"]] == [
        (1, 0.01), (2, 0.02), (3, 0.03), (4, 0.04), (5, 0.5), (6, 0.5), (7, 0.5)]
    assert [s for s, _ in curves["Policy/mean_std"]] == [1, 2, 3, 4, 5]


def test_a_child_run_continues_its_parents_compute_time(tmp_path):
    """A run started --init-from at iteration 2 of a drawn parent starts its time axis at the parent's
    compute time at iteration 2, not at the parent's end or at zero."""
    import json

    from fallrec.training.eval.training_curves import time_axes

    parent, child = tmp_path / "parent", tmp_path / "child"
    for run, steps, seconds in ((parent, range(1, 5), 360.0), (child, range(3, 6), 720.0)):
        w = SummaryWriter(str(run / "tb"))
        for it in steps:
            w.add_scalar("Perf/collection_time", seconds / 2, it)
            w.add_scalar("Perf/learning_time", seconds / 2, it)
            w.add_scalar("Train/unassisted_success", it / 10, it)
        w.close()
    (child / "config.json").write_text(json.dumps(
        {"init_from": {"checkpoint": str(parent / "checkpoints" / "model_2.pt"), "iteration": 2}}))
    runs = {child: read_curves(child), parent: read_curves(parent)}
    axes = time_axes(runs)
    assert axes[parent] == pytest.approx({1: 0.1, 2: 0.2, 3: 0.3, 4: 0.4})
    assert axes[child] == pytest.approx({3: 0.4, 4: 0.6, 5: 0.8})
    alone = time_axes({child: runs[child]})[child]  # parent not drawn: the child's own time from zero
    assert alone == pytest.approx({3: 0.2, 4: 0.4, 5: 0.6})
    out = tmp_path / "both.html"
    main([str(parent), str(child), "--out", str(out)])
    page = out.read_text()
    assert "training compute (hours, 2 cores)" in page and '"name":"child"' in page


def test_overlapped_iterations_count_their_wall_time_and_samples_follow_the_batch(tmp_path):
    """An overlapped iteration collects beside its update, so its compute is its wall time, not collect + learn;
    the samples axis uses each run's own batch (robots x steps), counted on from the parent's samples at a fork."""
    import json

    from fallrec.training.eval.training_curves import compute_hours, samples_at

    w = SummaryWriter(str(tmp_path / "tb"))
    for it in (11, 12):
        w.add_scalar("Perf/collection_time", 1800.0, it)
        w.add_scalar("Perf/learning_time", 1800.0, it)
    w.add_scalar("Perf/iteration_time", 2160.0, 12)  # only iteration 12 logged its wall time
    w.close()
    assert compute_hours(read_curves(tmp_path)) == pytest.approx({11: 1.0, 12: 1.6})
    assert samples_at(tmp_path, 100)(12) == 1200  # no config.json: the default batch
    (tmp_path / "config.json").write_text(json.dumps({
        "run": {"num_envs": 2048, "world_size": 1, "preset": {"algo": {"num_steps_per_env": 24}}},
        "init_from": {"iteration": 10, "total_samples": 5000}}))
    assert samples_at(tmp_path, 100)(12) == 5000 + 2 * 2048 * 24
