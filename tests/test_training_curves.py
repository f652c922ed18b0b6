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
