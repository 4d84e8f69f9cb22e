"""cocol_dist.report: threshold tables (per run and per seed group) and default thresholds."""
import pytest
from report_runs import load_all

from cocol_dist import report as rep


def test_threshold_table(runs):
    loaded = load_all(runs)
    table = rep.threshold_table(loaded, "accuracy", [0.90, 0.93, 0.95])
    got = {r["run"]: (r["final_mean"], [(c["round"], c["mb"]) for c in r["thresholds"]]) for r in table}
    assert got == {
        "CoCoL": (0.96, [(20, 4.0), (30, 6.0), (40, 8.0)]),
        "dsgd (5 robots)": (0.93, [(30, 15.0), (40, 20.0), (None, None)]),
        "centralized": (0.97, [(20, 0.0), (40, 0.0), (40, 0.0)]),
    }
    md = rep.markdown_table(loaded, "accuracy", [0.90, 0.93, 0.95])
    lines = md.strip().splitlines()
    # seconds: the rows' wall_time (0.1 s per round), the only clock these logs have
    assert lines[0].startswith("| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | seconds to ≥0.9 |")
    assert lines[2] == "| CoCoL | 0.96 | 20 | 4 | 2 | 30 | 6 | 3 | 40 | 8 | 4 |"
    assert lines[3] == "| dsgd (5 robots) | 0.93 | 30 | 15 | 3 | 40 | 20 | 4 | never | – | – |"
    assert lines[4] == "| centralized | 0.97 | 20 | 0 | 2 | 40 | 0 | 4 | 40 | 0 | 4 |"

    # lower is better: loss = 2 - 2 acc, so loss <= 0.2 <=> acc >= 0.9 and loss <= 0.1 <=> acc >= 0.95
    table = rep.threshold_table(loaded, "loss", [0.2, 0.1], higher_is_better=False)
    assert [[(c["round"], c["mb"]) for c in r["thresholds"]] for r in table] == [
        [(20, 4.0), (40, 8.0)], [(30, 15.0), (None, None)], [(20, 0.0), (40, 0.0)]]
    assert table[0]["final_mean"] == pytest.approx(0.08)
    assert "rounds to ≤0.2" in rep.markdown_table(loaded, "loss", [0.2, 0.1], higher_is_better=False)

    with pytest.raises(rep.ReportError, match="'ssim' is in no run"):
        rep.threshold_table(loaded, "ssim", [0.5])


def test_defaults(runs):
    loaded = load_all(runs)
    assert rep.default_thresholds(loaded, "accuracy") == [0.90, 0.93, 0.95]
    assert rep.default_higher_is_better("accuracy") and rep.default_higher_is_better("reward")
    assert not any(rep.default_higher_is_better(m) for m in ("loss", "mse", "consensus_error"))
    # best final loss: centralized, 2 - 2 * 0.97 = 0.06, from 2 - 2 * 0.6 = 0.8
    assert rep.default_thresholds(loaded, "loss") == pytest.approx([0.615, 0.43, 0.245, 0.06])


def test_group_threshold_table(seeds, runs):
    loaded = [rep.load_run(d) for d in seeds] + [rep.load_run(runs[1])]
    table = rep.threshold_table(loaded, "accuracy", [0.8, 0.9])
    group, dsgd = table
    assert group["run"] == "CoCoL" and group["seeds"] == 3 and dsgd["seeds"] == 1
    assert group["final_mean"] == pytest.approx((0.94 + 0.92 + 0.86) / 3)
    # seed means by round: 0.5, 0.7833, 0.8633, 0.9067: >= 0.8 at round 20, >= 0.9 at round 30
    assert [(c["round"], c["seeds_reached"]) for c in group["thresholds"]] == [(20, 3), (30, 2)]
    md = rep.markdown_table(loaded, "accuracy", [0.8, 0.9]).splitlines()
    assert md[0] == "| run | final mean accuracy | rounds to ≥0.8 | MB to ≥0.8 | seconds to ≥0.8 | seeds ≥0.8 " \
                    "| rounds to ≥0.9 | MB to ≥0.9 | seconds to ≥0.9 | seeds ≥0.9 |"
    # vs bytes the seeds share [0, 6 MB]: the seed mean reaches 0.8 at 4 MB but 0.9 only beyond 6 MB;
    # seconds (wall_time, 0.1 s per round): the seeds reach 0.8 at rounds 10, 10, 20 and 0.9 at 20, 30, never
    assert md[2] == "| CoCoL | 0.9067 | 20 | 4 | 1.33 (1–2) | 3/3 | 30 | n/a | 2.5 (2–3) | 2/3 |"
    assert md[3] == "| dsgd (5 robots) | 0.93 | 10 | 5 | 1 | 1/1 | 30 | 15 | 3 | 1/1 |"
    per_run = rep.threshold_table(loaded, "accuracy", [0.9], band="robots")
    assert [(r["run"], r["thresholds"][0]["round"]) for r in per_run] == [
        ("CoCoL [s0]", 20), ("CoCoL [s1]", 30), ("CoCoL [s2]", None), ("dsgd (5 robots)", 30)]
