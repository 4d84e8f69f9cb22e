"""Pieces of the shared runner that need no processes."""

import pytest
import torch

from cocol_dist import runner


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
