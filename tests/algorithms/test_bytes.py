"""Byte counters equal the analytic count m·d·b·k + 64·k per message, for every algorithm."""
import pytest

from cocol_dist.network import HEADER_BYTES
from harness import run_group
from workers import least_squares_run

N, ROUNDS, DIM = 5, 6, 10
ITEM = 8  # float64
# (vectors per message, messages) for each round after the first, and for round 0
MESSAGES = {
    "cocol": ([2], [2]),
    "dinno": ([1], [1]),
    "dsgt": ([1, 1], [1]),  # tracker then parameters; y⁰ = g⁰ needs no exchange
    "kgt": ([2], [2]),
    "dsgd": ([1], [1]),
    "allreduce": ([1], [1]),
}
OPTIONS = {"cocol": {"local_steps": 3}, "dinno": {"local_steps": 2}, "kgt": {"local_steps": 4}}


def _run_all(rank, n, topology):
    return {alg: least_squares_run(rank, n, {"algorithm": alg, "lr": 0.05, "rounds": ROUNDS, "topology": topology,
                                             "options": OPTIONS.get(alg, {})})
            for alg in MESSAGES}


@pytest.mark.parametrize("topology", ["ring", "random-varying"])
def test_counters_match_the_analytic_count(topology):
    results = run_group(_run_all, N, topology, timeout=120)
    for alg, (later, first) in MESSAGES.items():
        for rank, res in enumerate(results):
            r = res[alg]
            if alg == "allreduce":
                degrees = [N - 1] * ROUNDS
            else:
                degrees = [len(nb) for nb in r["neighbors"]]
            assert len(degrees) == ROUNDS
            expected = payload = 0
            for k, deg in enumerate(degrees):
                for m in (first if k == 0 else later):
                    payload += deg * m * DIM * ITEM
                    expected += deg * (m * DIM * ITEM + HEADER_BYTES)
            s = r["stats"]
            last = degrees[-1] * sum(m * DIM * ITEM + HEADER_BYTES for m in later)
            assert s["bytes_sent_last_round"] == last, (alg, rank)
            assert s["bytes_sent"] == expected, (alg, rank)
            assert s["payload_bytes_sent"] == payload, (alg, rank)
            assert s["bytes_received"] == expected, (alg, rank)  # symmetric links
            assert sum(s["bytes_sent_to"].values()) == expected
            assert s["header_bytes_sent"] == expected - payload
            assert s["monitor"]["bytes_sent"] == 0
    if topology == "random-varying":  # the schedule really changed the neighbourhoods
        assert len({tuple(nb) for nb in results[0]["cocol"]["neighbors"]}) > 1
