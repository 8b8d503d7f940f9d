import pytest

from lightning_canon.training.curves import plot_curves, read_metrics


def test_curves_read_and_plot(tmp_path):
    (tmp_path / "metrics.csv").write_text(
        "epoch,step,train/corr_ce,val/acc30\n0,9,5.5,\n0,19,5.0,\n0,19,,0.25\n1,29,4.5,0.5\n"
    )
    series = read_metrics(tmp_path / "metrics.csv")
    assert series["train/corr_ce"] == [(9, 5.5), (19, 5.0), (29, 4.5)]
    assert series["val/acc30"] == [(19, 0.25), (29, 0.5)]
    out = plot_curves(tmp_path)
    assert out.is_file() and out.stat().st_size > 1000


def test_curves_missing_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="metrics.csv"):
        plot_curves(tmp_path)
