"""Synthetic run directories for the cocol_dist.report tests: log rows, config.json + log.jsonl writers, and the
runs the tests share (written by the fixtures in conftest.py)."""
import json

import pytest
from click.testing import CliRunner

from cocol_dist import report as rep
from cocol_dist.cli import main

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


def seed_config(seed, **extra):
    return {"label": "CoCoL", "algorithm": "cocol", "task": "mnist", "robots": 5, "seed": seed,
            "out": f"runs/s{seed}", "graph": {"edges": [[0, seed + 1]]}, **extra}


# three seeds logged every 10 rounds; means 0.5 at round 0, then per seed: reach 0.9 at round 20 / 30 / never
SEED_ACC = {0: [0.50, 0.85, 0.91, 0.94], 1: [0.50, 0.80, 0.88, 0.92], 2: [0.50, 0.70, 0.80, 0.86]}


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000, path


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="cocol-dist")


def load_all(dirs):
    with pytest.warns(rep.ReportWarning, match="incomplete last line"):
        return [rep.load_run(d) for d in dirs]
