"""A real two-host run: two network namespaces joined by a veth pair, one torchrun per namespace.

Host A (10.231.7.1, node rank 0, ranks 0-1) and host B (10.231.7.2, node rank 1, ranks 2-3) reach each
other only over the veth pair; GLOO_SOCKET_IFNAME makes gloo bind to it. The namespace set-up lives in
benchmarks/wire_bytes.py (`two_hosts`, `run_team`). Needs root and iproute2 (CI runs as root and installs
iproute2); elsewhere the test is skipped with the reason.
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
