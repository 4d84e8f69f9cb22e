"""cocol_dist.report: loading runs, threshold tables, plots, report() and `cocol-dist report`, on synthetic runs."""
import json

import numpy as np

import pytest
from click.testing import CliRunner

pytest.importorskip("matplotlib")

from cocol_dist import report as rep  # noqa: E402
from cocol_dist.cli import main  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def row(rnd, nbytes, acc, spread=0.05, loss=None, robots=5):
    accs = [acc - spread + 2 * spread * i / max(robots - 1, 1) for i in range(robots)]
    loss = 2.0 - 2.0 * acc if loss is None else loss
    return {"round": rnd, "steps": 2 * rnd, "gradient_evaluations": 2 * rnd, "bytes": nbytes,
            "payload_bytes": int(nbytes * 0.98), "monitor_bytes": 100, "wall_time": 0.1 * rnd,
            "consensus_error": 0.01, "robots": {"accuracy": accs, "loss": [loss] * robots},
            "accuracy_mean": acc, "accuracy_min": min(accs), "accuracy_max": max(accs),
            "loss_mean": loss, "loss_min": loss - 0.1, "loss_max": loss + 0.1}


def write_run(path, config, rows, tail=""):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(config))
    (path / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + tail)
    return path


# cocol: 2 MB per 10 rounds, reaches 0.90 at round 20 (4 MB), 0.93 at 30 (6 MB), 0.95 at 40 (8 MB);
# its log ends in a truncated line (run stopped while writing).
COCOL = [row(0, 0, 0.50), row(10, 2_000_000, 0.85), row(20, 4_000_000, 0.91), row(30, 6_000_000, 0.94),
         row(40, 8_000_000, 0.96)]
# dsgd: 5 MB per 10 rounds, 0.90 first reached at round 30 (15 MB), never 0.95.
DSGD = [row(0, 0, 0.50), row(10, 5_000_000, 0.80), row(20, 10_000_000, 0.88), row(30, 15_000_000, 0.92),
        row(40, 20_000_000, 0.93)]
# centralized: one robot, no traffic.
CENTRAL = [row(0, 0, 0.60, 0, robots=1), row(20, 0, 0.90, 0, robots=1), row(40, 0, 0.97, 0, robots=1)]


@pytest.fixture
def runs(tmp_path):
    return [
        write_run(tmp_path / "cocol", {"label": "CoCoL", "algorithm": "cocol", "task": "mnist", "robots": 5}, COCOL,
                  tail='{"round": 50, "steps": 100, "bytes": 1000'),
        write_run(tmp_path / "dsgd", {"algorithm": "dsgd", "task": "mnist", "robots": 5}, DSGD),
        write_run(tmp_path / "central", {"label": "centralized", "algorithm": "centralized", "task": "mnist",
                                         "robots": 1}, CENTRAL),
    ]


def load_all(dirs):
    with pytest.warns(rep.ReportWarning, match="incomplete last line"):
        return [rep.load_run(d) for d in dirs]


def test_load_run(runs):
    cocol, dsgd, central = load_all(runs)
    assert len(cocol.rows) == 5 and cocol.rows[-1]["round"] == 40  # truncated line dropped
    assert cocol.label == "CoCoL" and dsgd.label == "dsgd (5 robots)" and central.label == "centralized"
    assert central.centralized and not cocol.centralized
    assert rep.metrics_of(cocol) == ["accuracy", "loss"]
    with pytest.warns(rep.ReportWarning):
        assert rep.load_run(runs[0] / "log.jsonl").path == runs[0]


def test_centralized_is_read_from_the_config_not_guessed_from_the_bytes(tmp_path):
    quiet = [row(0, 0, 0.5), row(10, 0, 0.9)]  # no algorithm traffic logged
    lone = rep.load_run(write_run(tmp_path / "lone", {"algorithm": "cocol", "robots": 1}, quiet))
    central = rep.load_run(write_run(tmp_path / "central", {"algorithm": "centralized", "robots": 1}, quiet))
    assert not lone.centralized and central.centralized


def test_load_errors(tmp_path, runs):
    with pytest.raises(rep.ReportError, match="does not exist"):
        rep.load_run(tmp_path / "nope")
    (runs[1] / "log.jsonl").unlink()
    with pytest.raises(rep.ReportError, match=r"dsgd has no log\.jsonl"):
        rep.load_run(runs[1])
    (runs[2] / "config.json").unlink()
    with pytest.raises(rep.ReportError, match=r"has no config\.json"):
        rep.load_run(runs[2])

    lines = [json.dumps(r) for r in DSGD]
    lines[2] = lines[2][:30]  # corrupt middle line: an error, not a warning
    bad = write_run(tmp_path / "bad", {}, [])
    (bad / "log.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(rep.ReportError) as e:
        rep.load_run(bad)
    assert "log.jsonl:3: not valid JSON" in str(e.value) and "\n" not in str(e.value)

    (bad / "log.jsonl").write_text("")
    with pytest.raises(rep.ReportError, match="empty"):
        rep.load_run(bad)
    (bad / "log.jsonl").write_text("[1, 2]\n")
    with pytest.raises(rep.ReportError, match=r"log\.jsonl:1: expected a JSON object"):
        rep.load_run(bad)
    (bad / "config.json").write_text("{oops")
    with pytest.raises(rep.ReportError, match=r"config\.json: not valid JSON"):
        rep.load_run(bad)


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
    assert lines[0].startswith("| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 |")
    assert lines[2] == "| CoCoL | 0.96 | 20 | 4 | 30 | 6 | 40 | 8 |"
    assert lines[3] == "| dsgd (5 robots) | 0.93 | 30 | 15 | 40 | 20 | never | – |"
    assert lines[4] == "| centralized | 0.97 | 20 | 0 | 40 | 0 | 40 | 0 |"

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


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000, path


def test_plot_metric(runs, tmp_path):
    loaded = load_all(runs)
    for x in ("round", "bytes", "gradient_evaluations", "steps"):
        assert_png(rep.plot_metric(loaded, "accuracy", x, tmp_path / "plots" / f"{x}.png"))
    assert_png(rep.plot_metric(loaded, "accuracy_mean", "bytes", tmp_path / "log.png", title="t", log_x=True))
    with pytest.raises(rep.ReportError, match="x must be one of"):
        rep.plot_metric(loaded, "accuracy", "time", tmp_path / "x.png")


def test_report(runs, tmp_path):
    out = tmp_path / "out"
    with pytest.warns(rep.ReportWarning):
        written = rep.report(runs, out)
    assert set(written) == {"accuracy_vs_rounds", "accuracy_vs_bytes", "loss_vs_rounds", "loss_vs_bytes",
                            "thresholds", "summary"}
    for key, path in written.items():
        assert path.parent == out and path.is_file()
        if key.endswith(("rounds", "bytes")):
            assert_png(path)
    md = written["thresholds"].read_text()
    assert "| CoCoL | 0.96 | 20 | 4 | 30 | 6 | 40 | 8 |" in md and "higher is better" in md
    summary = written["summary"].read_text()
    for name in ("accuracy_vs_rounds.png", "accuracy_vs_bytes.png", "loss_vs_rounds.png", "loss_vs_bytes.png"):
        assert f"]({name})" in summary
    assert "| CoCoL | 0.96 | 20 | 4 |" in summary

    with pytest.warns(rep.ReportWarning):
        written = rep.report(runs, tmp_path / "loss", metrics=["loss"], thresholds=[0.2])
    assert set(written) == {"loss_vs_rounds", "loss_vs_bytes", "thresholds", "summary"}
    assert "lower is better" in written["thresholds"].read_text()
    assert "| CoCoL | 0.08 | 20 | 4 |" in written["thresholds"].read_text()


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="cocol-dist")


def test_cli(runs, tmp_path):
    result = invoke("report", *runs, "--out", tmp_path / "cli", "--metric", "accuracy", "--thresholds", "0.9,0.95")
    assert result.exit_code == 0, result.output
    assert "| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | rounds to ≥0.95 |" in result.output
    assert "| dsgd (5 robots) | 0.93 | 30 | 15 | never | – |" in result.output
    assert "Warning:" in result.output and "incomplete last line" in result.output
    assert "accuracy_vs_bytes.png" in result.output and "summary.md" in result.output
    assert (tmp_path / "cli" / "accuracy_vs_rounds.png").read_bytes()[:8] == PNG_MAGIC

    result = invoke("report", *runs, "--out", tmp_path / "cli2", "-m", "accuracy", "--thresholds", "0.6",
                    "--lower-is-better")
    assert result.exit_code == 0, result.output
    assert "| CoCoL | 0.96 | 0 | 0 |" in result.output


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


# ---------------------------------------------------------------------------------------------------- seeds

def seed_config(seed, **extra):
    return {"label": "CoCoL", "algorithm": "cocol", "task": "mnist", "robots": 5, "seed": seed,
            "out": f"runs/s{seed}", "graph": {"edges": [[0, seed + 1]]}, **extra}


# three seeds logged every 10 rounds; means 0.5 at round 0, then per seed: reach 0.9 at round 20 / 30 / never
SEED_ACC = {0: [0.50, 0.85, 0.91, 0.94], 1: [0.50, 0.80, 0.88, 0.92], 2: [0.50, 0.70, 0.80, 0.86]}


@pytest.fixture
def seeds(tmp_path):
    return [write_run(tmp_path / f"s{sd}", seed_config(sd),
                      [row(10 * k, 1_000_000 * (sd + 2) * k, acc) for k, acc in enumerate(SEED_ACC[sd])])
            for sd in SEED_ACC]


def test_group_runs(seeds, runs, tmp_path):
    loaded = [rep.load_run(d) for d in seeds + runs[1:]]
    groups = rep.group_runs(loaded)
    assert [(label, [r.path.name for r in members]) for label, members in groups] == [
        ("CoCoL", ["s0", "s1", "s2"]), ("dsgd (5 robots)", ["dsgd"]), ("centralized", ["central"])]
    # same label, another learning rate: its own group, labels tell them apart; a repeated seed is not a group
    lr = write_run(tmp_path / "lr", seed_config(0, lr=0.1), [row(0, 0, 0.5)])
    lr2 = write_run(tmp_path / "lr2", seed_config(1, lr=0.1), [row(0, 0, 0.5)])
    again = write_run(tmp_path / "again", seed_config(0, lr=0.2), [row(0, 0, 0.5)])
    again2 = write_run(tmp_path / "again2", seed_config(0, lr=0.2), [row(0, 0, 0.5)])
    labels = [label for label, _ in rep.group_runs(seeds + [lr, lr2, again, again2])]
    assert labels == ["CoCoL [lr=unset]", "CoCoL [lr=0.1]", "CoCoL [again]", "CoCoL [again2]"]


def test_group_series_same_cadence(seeds):
    xs, mean, lo, hi = rep.group_series(seeds, "accuracy", "round")
    acc = np.array(list(SEED_ACC.values()))
    assert xs.tolist() == [0, 10, 20, 30]
    assert mean == pytest.approx(acc.mean(0)) and lo.tolist() == acc.min(0).tolist()
    assert hi.tolist() == acc.max(0).tolist()  # over seeds, not over robots (robots spread +-0.05)
    assert_png(rep.plot_metric(seeds, "accuracy", "round", seeds[0].parent / "g.png"))
    lines = rep._lines([rep.load_run(d) for d in seeds], "accuracy", "round", "auto")
    assert [(ln["label"], ln["kind"]) for ln in lines] == [("CoCoL (3 seeds)", "seeds")]
    lines = rep._lines([rep.load_run(d) for d in seeds], "accuracy", "round", "robots")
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


def test_group_threshold_table(seeds, runs):
    loaded = [rep.load_run(d) for d in seeds] + [rep.load_run(runs[1])]
    table = rep.threshold_table(loaded, "accuracy", [0.8, 0.9])
    group, dsgd = table
    assert group["run"] == "CoCoL" and group["seeds"] == 3 and dsgd["seeds"] == 1
    assert group["final_mean"] == pytest.approx((0.94 + 0.92 + 0.86) / 3)
    # seed means by round: 0.5, 0.7833, 0.8633, 0.9067: >= 0.8 at round 20, >= 0.9 at round 30
    assert [(c["round"], c["seeds_reached"]) for c in group["thresholds"]] == [(20, 3), (30, 2)]
    md = rep.markdown_table(loaded, "accuracy", [0.8, 0.9]).splitlines()
    assert md[0] == "| run | final mean accuracy | rounds to ≥0.8 | MB to ≥0.8 | seeds ≥0.8 | rounds to ≥0.9 " \
                    "| MB to ≥0.9 | seeds ≥0.9 |"
    # vs bytes the seeds share [0, 6 MB]: the seed mean reaches 0.8 at 4 MB but 0.9 only beyond 6 MB
    assert md[2] == "| CoCoL | 0.9067 | 20 | 4 | 3/3 | 30 | n/a | 2/3 |"
    assert md[3] == "| dsgd (5 robots) | 0.93 | 10 | 5 | 1/1 | 30 | 15 | 1/1 |"
    per_run = rep.threshold_table(loaded, "accuracy", [0.9], band="robots")
    assert [(r["run"], r["thresholds"][0]["round"]) for r in per_run] == [
        ("CoCoL [s0]", 20), ("CoCoL [s1]", 30), ("CoCoL [s2]", None), ("dsgd (5 robots)", 30)]


def test_env_steps_report(tmp_path):
    rl = [dict(row(10 * k, 1000 * k, acc), env_steps=500 * k) for k, acc in enumerate([0.5, 0.8, 0.92])]
    run = write_run(tmp_path / "rl", {"label": "ppo", "task": "rl", "robots": 5}, rl)
    written = rep.report([run], tmp_path / "out", metrics=["accuracy"], thresholds=[0.9])
    assert set(written) == {"accuracy_vs_rounds", "accuracy_vs_bytes", "accuracy_vs_env_steps", "thresholds",
                            "summary"}
    assert_png(written["accuracy_vs_env_steps"])
    md = written["thresholds"].read_text()
    assert "| run | final mean accuracy | rounds to ≥0.9 | MB to ≥0.9 | env steps to ≥0.9 |" in md
    assert "| ppo | 0.92 | 20 | 0.002 | 1000 |" in md
    assert "](accuracy_vs_env_steps.png)" in written["summary"].read_text()
    assert rep.X_AXES["env_steps"] == "environment steps"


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
