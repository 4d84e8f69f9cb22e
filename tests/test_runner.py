"""Pieces of the shared runner that need no processes."""

import copy
import json
import os

import pytest
import torch

from cocol_dist import runner, runtime
from cocol_dist.errors import UsageError
from cocol_dist.tasks.mnist import MNISTTask
from synthetic import write_mnist_test_set


def test_log_decay_matches_the_paper_codes_logspace_schedule():
    f = runner.log_decay(5e-3, 5e-4, 2000)
    assert f(0) == 1.0 and f(1999) == pytest.approx(0.1) and f(5000) == pytest.approx(0.1)
    assert 5e-3 * f(1000) == pytest.approx(5e-3 * 10 ** (-1000 / 1999))
    assert runner.log_decay(1e-3, None, 10)(7) == 1.0


def test_consensus_error_is_relative_rms_distance_to_the_average():
    assert runner.consensus_error([torch.ones(4)] * 3) == 0.0
    v = [torch.tensor([1.0, 0.0]), torch.tensor([3.0, 0.0])]
    assert runner.consensus_error(v) == pytest.approx(1.0 / 2.0)


def test_summarize_keeps_per_robot_values_and_their_range():
    row = runner.summarize([{"accuracy": 0.5, "loss": 2.0}, {"accuracy": 0.7, "loss": 1.0}])
    assert row["robots"]["accuracy"] == [0.5, 0.7]
    assert row["accuracy_mean"] == pytest.approx(0.6) and row["loss_min"] == 1.0 and row["loss_max"] == 2.0


# -- first-run papercuts: flags, one-line errors, the final line -------------------------------------


@pytest.fixture(scope="module")
def mnist_dir(tmp_path_factory):
    return write_mnist_test_set(tmp_path_factory.mktemp("mnist"), per_class=20, seed=3, learnable=True)


def help_entries(text):
    """--help text split into one entry per flag (an entry's help may span several lines)."""
    entries, current = [], []
    for line in text.splitlines():
        if line.startswith("  -") and current:
            entries.append(" ".join(current))
            current = []
        if line.startswith("  "):
            current.append(line.strip())
    return entries + [" ".join(current)]


def test_help_states_each_default_once_and_never_none():
    text = runner.build_parser(MNISTTask()).format_help()
    out = [e for e in help_entries(text) if e.startswith("--out")][0]
    assert out.count("(default") == 1 and "runs/<task>-<algorithm>-<time>" in out
    for entry in help_entries(text):
        assert entry.count("(default") <= 1, entry
        assert "(default: None)" not in entry and "(default: False)" not in entry, entry
    assert "(default: 2000)" in text and "(default: 120.0)" in text  # real defaults are still shown


def test_every_optimizer_and_compression_flag_reaches_the_optimizer_under_its_own_name():
    parser = runner.build_parser(MNISTTask())
    groups = [g for g in parser._action_groups if g.title.startswith(("optimizer", "compression"))]
    assert len(groups) == 2
    assert runner.OPTIMIZER_FLAGS == tuple(a.dest for g in groups for a in g._group_actions)
    args = parser.parse_args(["--algorithm", "cocol", "--mu", "0.25", "--compression", "qsgd:8",
                              "--consensus-step", "0.5", "--tracking-gradient", "fresh"])
    cfg = runner.optimizer_config(MNISTTask(), args)
    assert (cfg["mu"], cfg["compression"], cfg["consensus_step"], cfg["tracking_gradient"]) == (
        0.25, "qsgd:8", 0.5, "fresh")
    with pytest.raises(UsageError, match="--rho-scaling does not apply to --algorithm cocol"):
        runner.optimizer_config(MNISTTask(), parser.parse_args(["--rho-scaling", "2"]))


def test_every_float_flag_refuses_nan_and_inf_by_name():
    parser = runner.build_parser(MNISTTask())
    floats = [a for a in parser._actions if a.type is float]
    assert {"--lr", "--mu", "--timeout", "--link-failure"} <= {a.option_strings[0] for a in floats}
    for action in floats:  # every float flag, including ones added after this test was written
        for bad in ("nan", "inf"):
            with pytest.raises(UsageError, match=rf"argument {action.option_strings[0]}: expected a finite number, "
                                                 rf"got '{bad}' \(see mnist.py --help\)"):
                parser.parse_args([action.option_strings[0], bad])


@pytest.mark.parametrize("argv,text", [
    (["--lr", "-0.005"], "error: lr must be a positive number, got -0.005"),
    (["--mu", "-1"], "error: cocol: mu must be >= 0, got -1.0"),
    (["--local-steps", "0"], "error: cocol: local_steps must be an integer >= 1, got 0"),
    (["--algorithm", "dinno", "--rho", "0"], "error: dinno: rho must be > 0, got 0.0"),
    (["--lr-final", "-1"], "error: --lr-final must be > 0, got -1"),
    (["--timeout", "0"], "error: --timeout must be > 0 seconds, got 0"),
    (["--link-failure", "1.5"], "link failure probability must be in [0, 1), got 1.5"),
    (["--batch-size", "0"], "error: --batch-size, --centralized-batch, --train-subset and --val-subset must be >= 1"),
    (["--val-subset", "-5"], "--val-subset must be >= 1"),
    (["--download", "--no-download"], "error: --download (require the full MNIST) and --no-download contradict"),
    (["--split", "one-class"], "error: one-class split needs N dividing 10 (N=10: one digit per robot), got N=3"),
    (["--robots", "4"], "error: --robots 4 but torchrun started 3 processes"),
    (["--algorithm", "centralized"], "error: --algorithm centralized runs as one process (got 3)"),
    (["--algorithm", "adamw"], "error: argument --algorithm: invalid choice: 'adamw'"),
])
def test_bad_flags_end_every_rank_before_the_group_starts_one_line_from_rank_0(monkeypatch, capsys, mnist_dir,
                                                                              tmp_path, argv, text):
    """As under `torchrun --nproc_per_node 3`: every rank exits 2 before any process group or data, and only
    rank 0 prints, one line. (torchrun's MASTER_ADDR/PORT are left out: a rank that went past the checks
    would fail in cd.init with a different error.)"""
    base = ["--data-dir", mnist_dir, "--no-progress", "--out", str(tmp_path / "r"), "--split", "iid"]
    for rank in (0, 1, 2):
        monkeypatch.setenv("WORLD_SIZE", "3")
        monkeypatch.setenv("RANK", str(rank))
        with pytest.raises(SystemExit) as exc:
            runner.main(MNISTTask(), base + argv)
        assert exc.value.code == runner.USAGE_EXIT == 2
        assert not runtime.is_initialized()
        out, err = capsys.readouterr()
        assert out == ""
        if rank == 0:
            assert err.count("\n") == 1 and err.startswith("error: ") and text in err, err
        else:
            assert err == "", err


def test_the_centralized_reference_checks_its_flags_too(mnist_dir):
    parser = runner.build_parser(MNISTTask())
    for argv, text in ((["--lr", "0"], "lr must be a positive number, got 0.0"),
                       (["--local-steps", "0"], "centralized: local_steps must be an integer >= 1, got 0")):
        with pytest.raises(UsageError, match=text):
            runner.check_flags(MNISTTask(), parser.parse_args(["--algorithm", "centralized", "--data-dir", mnist_dir]
                                                              + argv))


def test_a_run_directory_that_holds_a_run_is_refused_before_the_group_starts(monkeypatch, mnist_dir, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "log.jsonl").write_text('{"round": 0}\n')
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("RANK", "2")  # not only rank 0, which writes the log, refuses it
    args = runner.build_parser(MNISTTask()).parse_args(["--data-dir", mnist_dir, "--split", "iid", "--out", str(out)])
    with pytest.raises(UsageError, match="log.jsonl already holds a run; choose another --out or pass --resume"):
        runner.check_flags(MNISTTask(), args)
    args.resume = True
    assert runner.check_flags(MNISTTask(), args) == []


def _sim(mnist_dir, tmp_path, robots, extra=()):
    return ["--backend", "sim", "--robots", str(robots), "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--rounds", "4", "--eval-every", "2", "--out", str(tmp_path / f"run{robots}"), *extra]


def test_a_team_of_one_is_warned_about_loudly(capsys, mnist_dir, tmp_path):
    runner.main(MNISTTask(), _sim(mnist_dir, tmp_path, 1, ["--split", "one-class"]))
    err = capsys.readouterr().err
    assert "warning: a team of ONE robot: cocol has no neighbour, sends 0 bytes" in err
    assert "pass --algorithm centralized" in err and "--backend sim --robots N" in err
    assert "warning: with --split one-class this one robot holds every training image, all ten digits" in err
    runner.main(MNISTTask(), _sim(mnist_dir, tmp_path, 2))
    assert "warning" not in capsys.readouterr().err


def test_the_last_line_reports_the_final_accuracy_and_the_megabytes(capsys, mnist_dir, tmp_path):
    out_dir = runner.main(MNISTTask(), _sim(mnist_dir, tmp_path, 3))
    last = capsys.readouterr().out.strip().splitlines()[-1]
    row = [json.loads(line) for line in open(os.path.join(out_dir, "log.jsonl"))][-1]
    assert last.startswith("[mnist] done in ")
    assert (f"round 4, accuracy mean {row['accuracy_mean']:.4f}, min {row['accuracy_min']:.4f} over 3 robots; "
            f"{row['bytes'] / 1e6:.2f} MB sent by all robots (+ {row['monitor_bytes'] / 1e6:.2f} MB of monitoring)"
            ) in last
    assert row["bytes"] > 0 and last.endswith(f"log: {os.path.join(out_dir, 'log.jsonl')}")


# -- the flag declaration and the centralized optimizer ---------------------------------------------


def test_every_flag_of_every_task_is_declared_once_with_whether_it_changes_results():
    from cocol_dist.tasks.mapping import MappingTask
    from cocol_dist.tasks.marl import MARLTask
    dests = {a.dest for task in (MNISTTask(), MappingTask(), MARLTask())
             for a in runner.build_parser(task)._actions if a.dest != "help"}
    assert dests == set(runner.FLAG_CHANGES_RESULTS)
    assert runner.RESUMABLE_FLAGS == {k for k, v in runner.FLAG_CHANGES_RESULTS.items() if not v}
    assert {"out", "resume", "threads", "scan_cache"} <= runner.RESUMABLE_FLAGS
    assert "seed" in runner.NOT_DISTINGUISHING and "seed" not in runner.RESUMABLE_FLAGS
    assert runner.RESUMABLE_FLAGS <= runner.NOT_DISTINGUISHING and "lr" not in runner.NOT_DISTINGUISHING


def test_centralized_optimizer_counts_rounds_follows_the_schedule_and_resumes():
    def make():
        torch.manual_seed(0)
        model = torch.nn.Linear(3, 1)
        opt = runner.CentralizedOptimizer(model.parameters(), lr=0.1, local_steps=2)
        return model, opt, torch.optim.lr_scheduler.LambdaLR(opt, runner.log_decay(0.1, 0.01, 5))

    def closure(model, opt):
        opt.zero_grad()
        loss = model(torch.ones(4, 3)).pow(2).mean()
        loss.backward()
        return loss

    model, opt, schedule = make()
    for k in range(3):  # three rounds of two steps
        opt.step(lambda: closure(model, opt))
        assert not opt.round_completed
        opt.step(lambda: closure(model, opt))
        assert opt.round_completed
        schedule.step()
    assert (opt.round, opt.steps, opt.gradient_evaluations) == (3, 6, 6)
    assert opt._inner.param_groups[0]["lr"] == pytest.approx(0.1 * runner.log_decay(0.1, 0.01, 5)(3))
    assert opt.local_traffic() == [(0, 0, 0, 0)] and opt.stats()["communication_seconds"] == 0.0
    assert len(opt.gather(opt.flat)) == 1 and opt.flat.shape == (4,)
    state, weights = copy.deepcopy(opt.state_dict()), model.state_dict()  # as a checkpoint file holds them
    other_model, other, other_schedule = make()
    other_model.load_state_dict(weights)
    other.load_state_dict(state)
    other_schedule.load_state_dict(schedule.state_dict())
    for o, m in ((opt, model), (other, other_model)):
        o.step(lambda: closure(m, o))
    assert other.steps == opt.steps == 7 and torch.equal(other.flat, opt.flat)
    with pytest.raises(ValueError, match="lr must be a positive number, got 0"):
        runner.CentralizedOptimizer(model.parameters(), lr=0)


def test_a_task_without_a_team_refuses_the_simulated_backend_by_name():
    class Alone(runner.Task):
        name = "alone"
        metrics = ("loss",)

    args = runner.build_parser(Alone()).parse_args(["--backend", "sim", "--robots", "2"])
    with pytest.raises(UsageError, match="the alone task has no simulated-network version"):
        runner.check_flags(Alone(), args)
