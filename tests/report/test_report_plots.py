"""cocol_dist.report: plot_metric writes PNGs."""
import pytest
from report_runs import assert_png, load_all

from cocol_dist import report as rep

pytest.importorskip("matplotlib")


def test_plot_metric(runs, tmp_path):
    loaded = load_all(runs)
    for x in ("round", "bytes", "gradient_evaluations", "steps", "time", "wall_time"):
        assert_png(rep.plot_metric(loaded, "accuracy", x, tmp_path / "plots" / f"{x}.png"))
    assert_png(rep.plot_metric(loaded, "accuracy_mean", "bytes", tmp_path / "log.png", title="t", log_x=True))
    with pytest.raises(rep.ReportError, match="x must be one of"):
        rep.plot_metric(loaded, "accuracy", "seconds", tmp_path / "x.png")
