"""cocol_dist.report: a seed group's combined curve and the lines a plot draws."""
import numpy as np
import pytest
from report_runs import SEED_ACC, assert_png, row, seed_config, write_run

from cocol_dist import report as rep
from cocol_dist.report.series import _lines

pytest.importorskip("matplotlib")


def test_group_series_same_cadence(seeds):
    xs, mean, lo, hi = rep.group_series(seeds, "accuracy", "round")
    acc = np.array(list(SEED_ACC.values()))
    assert xs.tolist() == [0, 10, 20, 30]
    assert mean == pytest.approx(acc.mean(0)) and lo.tolist() == acc.min(0).tolist()
    assert hi.tolist() == acc.max(0).tolist()  # over seeds, not over robots (robots spread +-0.05)
    assert_png(rep.plot_metric(seeds, "accuracy", "round", seeds[0].parent / "g.png"))
    lines = _lines([rep.load_run(d) for d in seeds], "accuracy", "round", "auto")
    assert [(ln["label"], ln["kind"]) for ln in lines] == [("CoCoL (3 seeds)", "seeds")]
    lines = _lines([rep.load_run(d) for d in seeds], "accuracy", "round", "robots")
    assert [ln["label"] for ln in lines] == ["CoCoL [s0]", "CoCoL [s1]", "CoCoL [s2]"]
    with pytest.raises(rep.ReportError, match="band must be one of"):
        rep.plot_metric(seeds, "accuracy", "round", seeds[0].parent / "x.png", band="runs")


def test_group_series_interpolates(seeds, tmp_path):
    # against bytes the seeds differ (2, 3, 4 MB per 10 rounds): common grid over [0, 6 MB], linear interpolation
    xs, mean, lo, hi = rep.group_series(seeds, "accuracy", "bytes")
    assert xs.tolist() == [0, 2e6, 3e6, 4e6, 6e6]
    at_2mb = [0.85, 0.5 + (0.80 - 0.5) * 2 / 3, 0.5 + (0.70 - 0.5) * 2 / 4]
    at_6mb = [0.94, 0.88, 0.70 + (0.80 - 0.70) * (6 - 4) / 4]  # s2: 6 MB lies between 4 MB (0.70) and 8 (0.80)
    assert mean[1] == pytest.approx(np.mean(at_2mb)) and lo[1] == pytest.approx(min(at_2mb))
    assert mean[-1] == pytest.approx(np.mean(at_6mb)) and hi[-1] == pytest.approx(max(at_6mb))
    # a seed stopped early: vs rounds the curve ends where every seed still has values
    short = write_run(tmp_path / "s3", seed_config(3), [row(0, 0, 0.4), row(10, 1, 0.6)])
    xs, mean, lo, hi = rep.group_series(seeds + [short], "accuracy", "round")
    assert xs.tolist() == [0, 10] and mean[1] == pytest.approx((0.85 + 0.80 + 0.70 + 0.6) / 4) and lo[0] == 0.4
