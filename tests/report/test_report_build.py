"""cocol_dist.report: report() writes the plots, tables and summary; `cocol-dist report`."""
import pytest
from report_runs import PNG_MAGIC, assert_png, invoke, row, write_run

from cocol_dist import report as rep

pytest.importorskip("matplotlib")


def test_report(runs, tmp_path):
    out = tmp_path / "out"
    with pytest.warns(rep.ReportWarning):
        written = rep.report(runs, out)
    assert set(written) == {"accuracy_vs_rounds", "accuracy_vs_bytes", "accuracy_vs_time", "loss_vs_rounds",
                            "loss_vs_bytes", "loss_vs_time", "thresholds", "summary"}
    for key, path in written.items():
        assert path.parent == out and path.is_file()
        if key.endswith(("rounds", "bytes", "time")):
            assert_png(path)
    md = written["thresholds"].read_text()
    assert "| CoCoL | 0.96 | 20 | 4 | 2 | 30 | 6 | 3 | 40 | 8 | 4 |" in md and "higher is better" in md
    assert "wall_time, the run's wall-clock time, evaluations included" in md
    summary = written["summary"].read_text()
    for name in ("accuracy_vs_rounds.png", "accuracy_vs_bytes.png", "accuracy_vs_time.png", "loss_vs_rounds.png",
                 "loss_vs_bytes.png", "loss_vs_time.png"):
        assert f"]({name})" in summary
    assert "| CoCoL | 0.96 | 20 | 4 | 2 |" in summary

    with pytest.warns(rep.ReportWarning):
        written = rep.report(runs, tmp_path / "loss", metrics=["loss"], thresholds=[0.2])
    assert set(written) == {"loss_vs_rounds", "loss_vs_bytes", "loss_vs_time", "thresholds", "summary"}
    assert "lower is better" in written["thresholds"].read_text()
    assert "| CoCoL | 0.08 | 20 | 4 | 2 |" in written["thresholds"].read_text()


def test_env_steps_report(tmp_path):
    rl = [dict(row(10 * k, 1000 * k, acc), env_steps=500 * k) for k, acc in enumerate([0.5, 0.8, 0.92])]
    run = write_run(tmp_path / "rl", {"label": "ppo", "task": "rl", "robots": 5}, rl)
    written = rep.report([run], tmp_path / "out", metrics=["accuracy"], thresholds=[0.9])
    assert set(written) == {"accuracy_vs_rounds", "accuracy_vs_bytes", "accuracy_vs_env_steps", "accuracy_vs_time",
                            "thresholds", "summary"}
    assert_png(written["accuracy_vs_env_steps"])
    md = written["thresholds"].read_text()
    assert "| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | env steps to ≥0.9 | seconds to ≥0.9 |" in md
    assert "| ppo | 0.92 | 20 | 0.002 | 1000 | 2 |" in md
    assert "](accuracy_vs_env_steps.png)" in written["summary"].read_text()
    assert rep.X_AXES["env_steps"] == "environment steps"


def test_cli(runs, tmp_path):
    result = invoke("report", *runs, "--out", tmp_path / "cli", "--metric", "accuracy", "--thresholds", "0.9,0.95")
    assert result.exit_code == 0, result.output
    assert "| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | seconds to ≥0.9 | rounds to ≥0.95 |" \
        in result.output
    assert "| dsgd (5 robots) | 0.93 | 30 | 15 | 3 | never | – | – |" in result.output
    assert "Warning:" in result.output and "incomplete last line" in result.output
    assert "accuracy_vs_bytes.png" in result.output and "summary.md" in result.output
    assert (tmp_path / "cli" / "accuracy_vs_rounds.png").read_bytes()[:8] == PNG_MAGIC

    result = invoke("report", *runs, "--out", tmp_path / "cli2", "-m", "accuracy", "--thresholds", "0.6",
                    "--lower-is-better")
    assert result.exit_code == 0, result.output
    assert "| CoCoL | 0.96 | 0 | 0 | 0 |" in result.output


@pytest.mark.parametrize("args, fragment", [
    (["report", "/no/such/run", "--out", "OUT"], "/no/such/run does not exist"),
    (["report", "RUN", "--out", "OUT", "--metric", "ssim"], "'ssim' is in no run"),
    (["report", "RUN", "--out", "OUT", "--thresholds", "0.9,x"], "comma-separated numbers"),
])
def test_cli_errors(runs, tmp_path, args, fragment):
    args = [str(runs[1]) if a == "RUN" else str(tmp_path / "o") if a == "OUT" else a for a in args]
    result = invoke(*args)
    assert result.exit_code != 0
    assert "Traceback" not in result.output and fragment in result.output, result.output
    assert result.output.strip().splitlines()[-1].startswith("Error:")


def test_cli_band(seeds, tmp_path):
    result = invoke("report", *seeds, "--out", tmp_path / "auto", "-m", "accuracy", "--thresholds", "0.9")
    assert result.exit_code == 0, result.output
    assert "| CoCoL | 0.9067 | 30 |" in result.output and "| 2/3 |" in result.output
    result = invoke("report", *seeds, "--out", tmp_path / "robots", "-m", "accuracy", "--thresholds", "0.9",
                    "--band", "robots")
    assert result.exit_code == 0, result.output
    for line in ("| CoCoL [s0] | 0.94 | 20 |", "| CoCoL [s1] | 0.92 | 30 |", "| CoCoL [s2] | 0.86 | never |"):
        assert line in result.output
    assert "seeds ≥" not in result.output
    assert invoke("report", *seeds, "--out", tmp_path / "x", "--band", "runs").exit_code != 0

