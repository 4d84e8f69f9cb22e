"""cocol_dist.report: reading run directories and grouping runs by seed."""
import json

import pytest
from report_runs import DSGD, load_all, row, seed_config, write_run

from cocol_dist import report as rep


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


def test_a_config_without_algorithm_falls_back_to_guessing_from_the_bytes(tmp_path):
    # logs from before the runner recorded the algorithm: no traffic in any row is taken for centralized
    quiet = rep.load_run(write_run(tmp_path / "quiet", {"robots": 1}, [row(0, 0, 0.5), row(10, 0, 0.9)]))
    talking = rep.load_run(write_run(tmp_path / "talking", {"robots": 5}, [row(0, 0, 0.5), row(10, 1000, 0.9)]))
    assert quiet.centralized and not talking.centralized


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
