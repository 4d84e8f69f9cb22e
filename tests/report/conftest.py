"""Fixtures of the cocol_dist.report tests: the run directories of report_runs, written into tmp_path."""
import pytest
from report_runs import CENTRAL, COCOL, DSGD, SEED_ACC, row, seed_config, write_run


@pytest.fixture
def runs(tmp_path):
    return [
        write_run(tmp_path / "cocol", {"label": "CoCoL", "algorithm": "cocol", "task": "mnist", "robots": 5}, COCOL,
                  tail='{"round": 50, "steps": 100, "bytes": 1000'),
        write_run(tmp_path / "dsgd", {"algorithm": "dsgd", "task": "mnist", "robots": 5}, DSGD),
        write_run(tmp_path / "central", {"label": "centralized", "algorithm": "centralized", "task": "mnist",
                                         "robots": 1}, CENTRAL),
    ]


@pytest.fixture
def seeds(tmp_path):
    return [write_run(tmp_path / f"s{sd}", seed_config(sd),
                      [row(10 * k, 1_000_000 * (sd + 2) * k, acc) for k, acc in enumerate(SEED_ACC[sd])])
            for sd in SEED_ACC]
