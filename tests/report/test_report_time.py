"""cocol_dist.report: the time axis (x="time" and the explicit clocks) and the seconds-to-threshold columns."""
import pytest
from report_runs import assert_png, row, seed_config, write_run

from cocol_dist import report as rep
from cocol_dist.report.plots import _x_label_and_legends
from cocol_dist.report.series import _lines
from cocol_dist.report.tables import _fmt_seconds

pytest.importorskip("matplotlib")

ACC = [0.5, 0.8, 0.92, 0.95]  # >= 0.9 first at the third evaluation (round 20)


def timed(rows, evaluation=0.0, simulated=None, compute=0.5):
    """Rows with the clocks the runner logs now: evaluation_seconds grows by `evaluation` per
    evaluation, training_time = wall_time - evaluation_seconds, and simulated_time when `simulated` is given
    (seconds per round on the modelled link)."""
    out = []
    for k, r in enumerate(rows):
        evaluated = evaluation * k
        r = dict(r, evaluation_seconds=evaluated, training_time=r["wall_time"] - evaluated,
                 compute_seconds=compute * r["round"], communication_seconds=0.01 * r["round"])
        if simulated is not None:
            r["simulated_time"] = simulated * r["round"]
        out.append(r)
    return out


def plain(acc=ACC, wall=0.1):
    rows = [row(10 * k, 1_000_000 * k, a) for k, a in enumerate(acc)]
    for r in rows:
        r["wall_time"] = wall * r["round"]
    return rows


@pytest.fixture
def clocks(tmp_path):
    """Four runs, one per clock "time" can resolve to: simulated (3 s a round on the link), training (wall time
    1 s a round less 0.5 s per evaluation before it), wall time only (0.1 s a round: a log from before the runner
    logged the other clocks), none."""
    bare = [{k: v for k, v in r.items() if k != "wall_time"} for r in plain()]
    return {
        "sim": rep.load_run(write_run(tmp_path / "sim", {"label": "sim", "algorithm": "cocol"},
                                      timed(plain(wall=1.0), evaluation=0.5, simulated=3.0))),
        "train": rep.load_run(write_run(tmp_path / "train", {"label": "train", "algorithm": "dsgd"},
                                        timed(plain(wall=1.0), evaluation=0.5))),
        "wall": rep.load_run(write_run(tmp_path / "wall", {"label": "wall", "algorithm": "dsgd"}, plain())),
        "none": rep.load_run(write_run(tmp_path / "none", {"label": "none", "algorithm": "dsgd"}, bare)),
    }


def test_time_resolves_to_simulated_then_training_then_wall_time(clocks):
    assert {name: run.time_axis for name, run in clocks.items()} == {
        "sim": "simulated_time", "train": "training_time", "wall": "wall_time", "none": None}
    assert clocks["sim"].series("accuracy", "time")[0].tolist() == [0, 30, 60, 90]
    # training_time at rounds 0, 10, 20, 30: wall 0, 10, 20, 30 less 0, 0.5, 1, 1.5 s of evaluation
    assert clocks["train"].series("accuracy", "time")[0].tolist() == [0, 9.5, 19, 28.5]
    assert clocks["wall"].series("accuracy", "time")[0] == pytest.approx([0, 1, 2, 3])
    assert clocks["none"].series("accuracy", "time")[0].size == 0
    # an explicit clock is read as it is, even where "time" would prefer another
    assert clocks["sim"].series("accuracy", "training_time")[0].tolist() == [0, 9.5, 19, 28.5]
    assert clocks["sim"].series("accuracy", "wall_time")[0].tolist() == [0, 10, 20, 30]


def test_seconds_are_shown_without_exponents():
    assert [_fmt_seconds(v) for v in (5.3e-06, 0.5, 0.123, 1.333, 36.67, 1234.5, None)] == [
        "0", "0.5", "0.12", "1.33", "36.7", "1234", "n/a"]


def test_a_clock_logged_as_null_does_not_count(tmp_path):
    rows = [dict(r, simulated_time=None) for r in timed(plain())]
    assert rep.load_run(write_run(tmp_path / "r", {"algorithm": "cocol"}, rows)).time_axis == "training_time"


def test_time_axis_label_names_the_clock_and_says_when_runs_mix_them(clocks):
    def label_and_legends(names):
        return _x_label_and_legends(_lines([clocks[n] for n in names], "accuracy", "time", "auto"), "time")

    assert label_and_legends(["train"]) == ("training time, evaluations left out (s)", ["train"])
    assert label_and_legends(["wall"]) == ("wall-clock time (s)", ["wall"])
    assert label_and_legends(["sim", "train", "wall"]) == (
        "time (s): simulated / training (measured) / wall clock (measured)",
        ["sim [simulated]", "train [training (measured)]", "wall [wall clock (measured)]"])
    # explicit clocks are labelled by their name alone
    assert _x_label_and_legends(_lines([clocks["sim"]], "accuracy", "wall_time", "auto"), "wall_time") == (
        "wall-clock time (s)", ["sim"])


def test_seconds_to_threshold_per_run(clocks):
    table = rep.threshold_table(list(clocks.values()), "accuracy", [0.9, 0.99])
    got = {r["run"]: (r["time_axis"], [(c["round"], c["seconds"]) for c in r["thresholds"]]) for r in table}
    assert got == {"sim": ("simulated_time", [(20, 60.0), (None, None)]),
                   "train": ("training_time", [(20, 19.0), (None, None)]),
                   "wall": ("wall_time", [(20, pytest.approx(2.0)), (None, None)]),
                   "none": (None, [(20, None), (None, None)])}
    md = rep.markdown_table([clocks["train"], clocks["none"]], "accuracy", [0.9, 0.99]).splitlines()
    assert md[0] == "| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | seconds to ≥0.9 | rounds to ≥0.99 " \
                    "| MB to ≥0.99 | seconds to ≥0.99 |"
    assert md[2:] == ["| train | 0.95 | 20 | 2 | 19 | never | – | – |",
                      "| none | 0.95 | 20 | 2 | n/a | never | – | – |"]
    # runs on different clocks: each cell says which
    md = rep.markdown_table([clocks["sim"], clocks["train"]], "accuracy", [0.9]).splitlines()
    assert md[2:] == ["| sim | 0.95 | 20 | 2 | 60 (simulated_time) |", "| train | 0.95 | 20 | 2 | 19 (training_time) |"]


def test_seconds_to_threshold_of_a_seed_group_is_mean_and_range_over_seeds(tmp_path):
    # seeds 0..2 reach 0.9 at rounds 20, 20 and 30; training time per round 1, 1.5, 2 s (no evaluation time)
    accs = {0: ACC, 1: [0.5, 0.8, 0.91, 0.93], 2: [0.5, 0.7, 0.85, 0.90]}
    seeds = [write_run(tmp_path / f"s{sd}", seed_config(sd), timed(plain(accs[sd], wall=1 + 0.5 * sd)))
             for sd in accs]
    no_clock = [{k: v for k, v in r.items() if k != "wall_time"} for r in plain([0.5, 0.5, 0.5, 0.5])]
    lone = write_run(tmp_path / "lone", {"label": "lone", "algorithm": "dsgd"}, no_clock)
    group, alone = rep.threshold_table(seeds + [lone], "accuracy", [0.9, 0.95])
    reach = group["thresholds"]
    assert group["time_axis"] == "training_time" and [c["seeds_reached"] for c in reach] == [3, 1]
    # 0.9: seed seconds 20, 30, 60; 0.95: only seed 0, at round 30 (30 s)
    assert (reach[0]["seconds"], reach[0]["seconds_min"], reach[0]["seconds_max"]) == (pytest.approx(110 / 3), 20, 60)
    assert (reach[1]["seconds"], reach[1]["seconds_min"], reach[1]["seconds_max"]) == (30, 30, 30)
    assert alone["time_axis"] is None and alone["thresholds"][0]["seconds"] is None
    md = rep.markdown_table(seeds + [lone], "accuracy", [0.9, 0.95]).splitlines()
    # the seed mean (0.8933 at round 20, 0.9267 at 30) reaches 0.9 at round 30 and 0.95 never: rounds and MB
    # come from the seed-mean curve, seconds from the seeds that reached it on their own
    assert md[2] == "| CoCoL | 0.9267 | 30 | 3 | 36.7 (20–60) | 3/3 | never | – | 30 | 1/3 |"
    assert md[3] == "| lone | 0.5 | never | – | – | 0/1 | never | – | – | 0/1 |"
    # band="robots": every seed on its own row, its own seconds
    per_seed = rep.threshold_table(seeds, "accuracy", [0.9], band="robots")
    assert [r["thresholds"][0]["seconds"] for r in per_seed] == [20, 30, 60]


def test_group_series_and_plot_against_time(tmp_path):
    seeds = [write_run(tmp_path / f"s{sd}", seed_config(sd), timed(plain(wall=1 + sd))) for sd in range(2)]
    xs, mean, lo, hi = rep.group_series(seeds, "accuracy", "time")
    # training time 0, 10, 20, 30 s and 0, 20, 40, 60 s: interpolated over the [0, 30 s] both cover
    assert xs.tolist() == [0, 10, 20, 30]
    assert mean[1] == pytest.approx((0.8 + (0.5 + 0.8) / 2) / 2) and lo[1] == pytest.approx(0.65) and hi[1] == 0.8
    assert_png(rep.plot_metric(seeds, "accuracy", "time", tmp_path / "t.png"))


def test_an_axis_no_run_logs_is_an_error_naming_the_logs(clocks, tmp_path):
    wall, none = clocks["wall"], clocks["none"]
    with pytest.raises(rep.ReportError) as e:
        rep.plot_metric([wall], "accuracy", "simulated_time", tmp_path / "x.png")
    assert str(e.value) == (f"x axis 'simulated_time' is in no run: {wall.path / 'log.jsonl'} log no simulated_time "
                            "(axes logged: round, bytes, gradient_evaluations, steps, time, wall_time)")
    with pytest.raises(rep.ReportError, match=r"x axis 'time' is in no run: .*none/log\.jsonl log no simulated_time, "
                                              r"training_time or wall_time \(axes logged: round, bytes,"):
        rep.group_series([none], "accuracy", "time")
    with pytest.raises(rep.ReportError, match=r"x axis 'env_steps' is in no run: 2 runs \(.*wall/log\.jsonl, \.\.\.\)"):
        rep.plot_metric([wall, none], "accuracy", "env_steps", tmp_path / "x.png")
    with pytest.raises(rep.ReportError, match="x must be one of round, bytes, .*, not 'seconds'"):
        rep.group_series([wall], "accuracy", "seconds")
    assert not (tmp_path / "x.png").exists()


def test_report_draws_against_time_and_tabulates_seconds(clocks, tmp_path):
    written = rep.report([clocks["sim"], clocks["train"]], tmp_path / "out", metrics=["accuracy"], thresholds=[0.9])
    assert_png(written["accuracy_vs_time"])
    md = written["thresholds"].read_text()
    assert "| sim | 0.95 | 20 | 2 | 60 (simulated_time) |" in md
    assert "simulated_time, the time a real team on the run's modelled link would have needed" in md
    assert "training_time, the run's wall-clock time less the time spent evaluating" in md
    assert "wall_time, the run's" not in md
    assert "](accuracy_vs_time.png)" in written["summary"].read_text()


def test_report_of_logs_without_any_clock(clocks, tmp_path):
    written = rep.report([clocks["none"]], tmp_path / "out", metrics=["accuracy"], thresholds=[0.9])
    assert set(written) == {"accuracy_vs_rounds", "accuracy_vs_bytes", "thresholds", "summary"}
    md = written["thresholds"].read_text()
    assert "seconds" not in md and "| none | 0.95 | 20 | 2 |" in md
    assert rep.threshold_table([clocks["none"]], "accuracy", [0.9])[0]["thresholds"][0]["seconds"] is None
