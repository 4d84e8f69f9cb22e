"""A real two-host run: two network namespaces joined by a veth pair, one torchrun per namespace.

Host A (10.231.7.1, node rank 0, ranks 0-1) and host B (10.231.7.2, node rank 1, ranks 2-3) reach each
other only over the veth pair; GLOO_SOCKET_IFNAME makes gloo bind to it. The namespace set-up lives in
benchmarks/wire_bytes.py (`two_hosts`, `run_team`). The second test takes the veth down mid-run and
checks that every robot stops within --timeout, a robot on each host naming its silent neighbour. Needs root
and iproute2 (CI runs as root and installs iproute2); elsewhere the test is skipped with the reason.
"""
from __future__ import annotations

import importlib.util
import os
import re
import sys
import warnings

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("_cocol_bench_wire_bytes",
                                               os.path.join(ROOT, "benchmarks", "wire_bytes.py"))
wire_bytes = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = wire_bytes  # dataclasses look their module up there
_spec.loader.exec_module(wire_bytes)

# 4 robots on ring(4) with the demo's default lr get well below 1e-2 of θ* within 100 rounds.
ROUNDS = 100
DIM = 10            # examples/quadratic.py --dim default
DEGREE = 2          # ring(4)
TIMEOUT = 150.0


@pytest.fixture
def hosts():
    ctx = wire_bytes.two_hosts("cocoltest")
    try:
        a, b = ctx.__enter__()
    except wire_bytes.NetnsUnavailable as e:
        # never silent: the reason goes to stdout, the warnings summary and the skip report (-rs)
        print(f"SKIP test_multihost: {e}")
        warnings.warn(f"test_multihost skipped: cannot create network namespaces: {e}")
        pytest.skip(f"cannot create network namespaces: {e}")
    try:
        yield a, b
    finally:  # removes both namespaces (and the veth pair) even when the test failed
        ctx.__exit__(None, None, None)


def test_two_hosts_over_veth(hosts):
    a, b = hosts
    args = ["--algorithm", "cocol", "--rounds", str(ROUNDS), "--print-every", "20"]
    (rc_a, out_a), (rc_b, out_b) = wire_bytes.run_team([a, b], "examples/quadratic.py", args, port=29500,
                                                       timeout=TIMEOUT)
    both = f"--- node 0 ({a.ns}) ---\n{out_a[-4000:]}\n--- node 1 ({b.ns}) ---\n{out_b[-4000:]}"
    assert rc_a == 0 and rc_b == 0, f"exit codes {rc_a}, {rc_b}\n{both}"
    assert "4 robots" in out_a, both
    rows = re.findall(r"round\s+(\d+)\s+max ‖θᵢ − θ\*‖ = (\S+)\s+bytes sent by rank 0 = ([\d,]+)", out_a)
    assert rows, both
    last_round, distance, sent = int(rows[-1][0]), float(rows[-1][1]), int(rows[-1][2].replace(",", ""))
    assert last_round == ROUNDS, both
    assert distance < 1e-2, both
    per_message = 2 * DIM * 8 + 48      # θ̂ and y in float64, plus the 48-byte header
    assert sent == ROUNDS * DEGREE * per_message, both


LINK_TIMEOUT = 8.0  # --timeout of the link-down run: how long a robot waits for a silent neighbour


def test_a_link_that_stops_passing_traffic_ends_the_run_naming_the_neighbour_and_keeps_whole_files(hosts, tmp_path):
    """The veth taken down mid-run (no reset, packets just vanish, as when a radio goes out of range):
    every robot stops within --timeout (plus slack), a robot on each host names its silent neighbour,
    the log holds only whole rows and every checkpoint loads."""
    import json
    import subprocess
    import time

    import torch

    from synthetic import write_mnist_test_set

    a, b = hosts
    (tmp_path / "mnist").mkdir()
    data = write_mnist_test_set(tmp_path / "mnist", per_class=30, seed=1, learnable=True)
    run = tmp_path / "run"
    args = ["--algorithm", "cocol", "--split", "two-classes", "--rounds", "100000", "--eval-every", "5",
            "--checkpoint-every", "5", "--no-progress", "--out", str(run), "--data-dir", str(data),
            "--timeout", str(LINK_TIMEOUT)]
    procs = []
    try:
        for k, h in enumerate((a, b)):
            env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME=h.ifname,
                       PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
            cmd = wire_bytes.node_command(h, k, a, 29530, "examples/mnist.py", args, cli=True)
            procs.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                          text=True, start_new_session=True))
        log = run / "log.jsonl"
        deadline = time.monotonic() + TIMEOUT
        while time.monotonic() < deadline and not (log.exists() and len(log.read_text().splitlines()) >= 3):
            assert all(p.poll() is None for p in procs), "the run ended before the link went down"
            time.sleep(0.2)
        assert log.exists(), "the run never logged"
        subprocess.run(["ip", "-n", a.ns, "link", "set", "dev", a.ifname, "down"], check=True, timeout=30)
        down = time.monotonic()
        outputs = [p.communicate(timeout=LINK_TIMEOUT + 60)[0] for p in procs]
        stopped_after = time.monotonic() - down
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait()
    errors = ["\n".join(line for line in o.splitlines() if line.startswith("error:")) for o in outputs]
    both = "\n".join(f"--- node {k} ---\n{e}\n...\n{o[-2000:]}" for k, (e, o) in enumerate(zip(errors, outputs)))
    assert all(p.returncode != 0 for p in procs), both
    assert stopped_after < LINK_TIMEOUT + 30, both
    # On each host a robot names its silent neighbour across the link (ring(4), ranks 0,1 | 2,3: 0-3 and
    # 1-2). Not necessarily every robot: once one exits, its torchrun stops the others on that host.
    for node, pairs in ((0, ((0, 3), (1, 2))), (1, ((2, 1), (3, 0)))):
        assert any(re.search(rf"error: NeighborTimeout: rank {rank}, round \d+: .*neighbour rank {neighbour}: it "
                             rf"did not answer within {LINK_TIMEOUT:g} s", errors[node])
                   for rank, neighbour in pairs), both
    rows = [json.loads(line) for line in log.read_text().splitlines()]  # whole rows only
    assert [r["round"] for r in rows] == [5 * k for k in range(len(rows))]
    for robot in range(4):
        saved = sorted((run / "checkpoints" / f"robot{robot}").iterdir())
        assert saved and not [p for p in saved if p.suffix == ".tmp"], saved
        for path in saved:
            torch.load(path, weights_only=False)
