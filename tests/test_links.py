"""The link model: rates and delays, the per-robot clocks, link files, and the runner's simulated_time."""

import json
import math
import re

import pytest

from cocol_dist import links, runner
from cocol_dist.errors import UsageError
from cocol_dist.links import Link, LinkError, LinkModel, TeamClock, parse_delay, parse_rate
from cocol_dist.tasks.mnist import MNISTTask
from harness import crash_then_resume
from synthetic import write_mnist_test_set


@pytest.mark.parametrize("text,expected", [("1mbit", 1e6), ("10Mbit/s", 1e7), ("500kbit", 5e5), ("2e6", 2e6),
                                           ("1.5gbit", 1.5e9), (3000, 3000.0), ("inf", math.inf)])
def test_rates_read_as_tc_writes_them(text, expected):
    assert parse_rate(text) == expected


@pytest.mark.parametrize("text", ["fast", "10 MB", "-1mbit", "0", "mbit"])
def test_a_bad_rate_is_named_with_the_accepted_forms(text):
    with pytest.raises(LinkError, match="link rate .*(bit|> 0)"):
        parse_rate(text)


def test_delays_in_seconds_and_bad_ones_named():
    assert parse_delay("20ms") == pytest.approx(0.02) and parse_delay("0.5s") == 0.5
    assert parse_delay("150us") == pytest.approx(1.5e-4) and parse_delay(2) == 2.0
    with pytest.raises(LinkError, match="link delay 'soon'"):
        parse_delay("soon")


def test_unicast_sends_one_neighbour_after_another_and_waits_for_the_slowest_message():
    # line 0 - 1 - 2 at 8 kbit/s: 1000 bytes take 1 s; robot 1 sends to 0 then 2
    clock = TeamClock(LinkModel("8kbit", delay="0.25s"), robots=3)
    clock.advance(compute=[0.5, 0.5, 0.5], sent=[{1: 1000}, {0: 1000, 2: 1000}, {1: 1000}])
    # robot 0: own send done at 1.5; robot 1's message to 0 arrives at 1.5 + 0.25
    # robot 1: its sends are done at 2.5; messages of 0 and 2 arrive at 1.75
    # robot 2: robot 1's second message arrives at 2.5 + 0.25
    assert clock.clocks == pytest.approx([1.75, 2.5, 2.75])
    assert clock.time == pytest.approx(2.75)
    clock.advance(compute=[0.0, 0.0, 0.0], sent=[{}, {}, {}])  # an idle round costs nothing
    assert clock.clocks == pytest.approx([1.75, 2.5, 2.75])


def test_broadcast_reaches_every_neighbour_with_one_transmission():
    clock = TeamClock(LinkModel("8kbit", medium="broadcast"), robots=3)
    clock.advance(compute=[0.0, 0.0, 0.0], sent=[{1: 1000}, {0: 1000, 2: 1000}, {1: 1000}])
    assert clock.clocks == pytest.approx([1.0, 1.0, 1.0])


def test_each_sequential_exchange_pays_the_delay_and_overhead_adds_air_time():
    clock = TeamClock(LinkModel("inf", delay="10ms"), robots=2)
    clock.advance([0.0, 0.0], [{1: 10}, {0: 10}], exchanges=3)
    assert clock.clocks == pytest.approx([0.03, 0.03])
    model = LinkModel("8kbit", overhead=0.5)
    assert model.transfer_seconds(1000, model.default) == pytest.approx(1.5)


def test_edges_on_one_channel_queue_behind_each_other(tmp_path):
    # two hosts: robots 0,1 behind one shaped link A->B, 2,3 behind B->A; edges inside a host are free
    spec = {"rate": "inf", "channels": {"A->B": "8kbit", "B->A": "8kbit"},
            "edges": [{"src": 1, "dst": 2, "channel": "A->B"}, {"src": 0, "dst": 3, "channel": "A->B"},
                      {"src": 2, "dst": 1, "channel": "B->A"}, {"src": 3, "dst": 0, "channel": "B->A"}]}
    path = tmp_path / "veth.json"
    path.write_text(json.dumps(spec))
    model = LinkModel.from_file(str(path))
    assert model.link(1, 2) == Link(8000.0, 0.0, "A->B") and model.link(0, 1).rate == math.inf
    clock = TeamClock(model, robots=4)
    ring = [{1: 1000, 3: 1000}, {0: 1000, 2: 1000}, {1: 1000, 3: 1000}, {2: 1000, 0: 1000}]
    clock.advance([0.0] * 4, ring)
    assert clock.time == pytest.approx(2.0)  # two 1-s messages through each direction's one link
    with pytest.raises(LinkError, match="edge\\(s\\) \\[\\(0, 3\\), \\(3, 0\\)\\] but the team has robots 0..2"):
        TeamClock(model, robots=3)


@pytest.mark.parametrize("spec,text", [
    ({"rate": "1mbit", "edges": [{"src": 0, "dst": 1, "channel": "air"}]}, "channel 'air'"),
    ({"rate": "1mbit", "edges": [{"src": 0}]}, "edge #0: expected an object with src and dst"),
    ({"rate": "1mbit", "speed": 3}, "unknown key\\(s\\) speed"),
    ({"rate": "quick"}, "link rate 'quick'"),
])
def test_a_bad_link_file_names_the_file_and_the_problem(tmp_path, spec, text):
    path = tmp_path / "links.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(LinkError, match=f"link file .*links.json: .*{text}"):
        LinkModel.from_file(str(path))


def test_clocks_round_trip_through_state_dict():
    clock = TeamClock(LinkModel("1mbit"), robots=2)
    clock.advance([0.1, 0.2], [{1: 500}, {0: 500}])
    other = TeamClock(LinkModel("1mbit"), robots=2)
    other.load_state_dict(clock.state_dict())
    assert other.clocks == clock.clocks
    with pytest.raises(ValueError, match="for 2 robots, this team has 3"):
        TeamClock(LinkModel("1mbit"), robots=3).load_state_dict(clock.state_dict())


def test_several_rates_price_the_same_run():
    models = links.models_from_flags(["1mbit", "10mbit"], delay="5ms")
    assert [m.default.rate for m in models] == [1e6, 1e7] and all(m.default.delay == 0.005 for m in models)
    assert links.models_from_flags(None) == []


# -- the runner: simulated_time in every row ---------------------------------------------------------


@pytest.fixture(scope="module")
def mnist_dir(tmp_path_factory):
    return write_mnist_test_set(tmp_path_factory.mktemp("mnist"), per_class=20, seed=3, learnable=True)


def _rows(out):
    return [json.loads(line) for line in open(out / "log.jsonl", encoding="utf-8")]


def test_a_simulated_team_logs_the_time_its_link_would_take(mnist_dir, tmp_path):
    out = tmp_path / "run"
    runner.run(MNISTTask(), ["--backend", "sim", "--robots", "4", "--split", "two-classes", "--rounds", "4",
                             "--eval-every", "2", "--data-dir", str(mnist_dir), "--no-progress", "--out", str(out),
                             "--link-rate", "1mbit", "10mbit", "--link-delay", "10ms", "--compute-time", "0.5",
                             "--compression", "qsgd:8", "--no-consensus-error"])
    rows = _rows(out)
    assert all("consensus_error" not in r for r in rows)  # no model gathered for it
    assert [r["round"] for r in rows] == [0, 2, 4]
    # ring(4), equal messages: each robot sends one message to each of its 2 neighbours a round, one
    # after the other, then waits for theirs (arriving at the same time, one delay later)
    message = rows[-1]["bytes"] / (4 * 4 * 2)
    for r in rows:
        for label, rate in (("1mbit", 1e6), ("10mbit", 1e7)):
            per_round = 0.5 + 2 * 8 * message / rate + 0.01
            assert r["simulated_times"][label] == pytest.approx(r["round"] * per_round, rel=1e-9)
        assert r["simulated_time"] == r["simulated_times"]["1mbit"]
        assert r["training_time"] == pytest.approx(r["wall_time"] - r["evaluation_seconds"])
        assert 0 <= r["compute_seconds"] <= r["training_time"]
    config = json.loads((out / "config.json").read_text())
    assert [link["rate"] for link in config["links"]] == ["1mbit", "10mbit"]


def test_link_flags_are_refused_where_there_is_no_simulated_team(mnist_dir, tmp_path, capsys):
    for extra, text in ((["--link-rate", "1mbit"], "--link-rate: the link model prices a simulated team"),
                        (["--backend", "sim", "--robots", "2", "--link-delay", "5ms"], "without a link"),
                        (["--backend", "sim", "--robots", "2", "--link-rate", "fast"], "link rate 'fast'")):
        with pytest.raises(UsageError, match=re.escape(text)):
            runner.run(MNISTTask(), ["--split", "two-classes", "--rounds", "2", "--data-dir", str(mnist_dir),
                                     "--out", str(tmp_path / "x"), *extra])


def test_a_resumed_team_continues_its_link_clocks(mnist_dir, tmp_path):
    """The clocks are in the checkpoint: a team that crashed and resumed logs the simulated times of an
    uninterrupted run (with --compute-time the clock does not depend on this machine's speed)."""
    def argv(out):
        return ["--backend", "sim", "--robots", "3", "--split", "two-classes", "--rounds", "8", "--eval-every", "2",
                "--checkpoint-every", "2", "--resume", "--data-dir", str(mnist_dir), "--no-progress", "--out", str(out),
                "--link-rate", "1mbit", "--compute-time", "0.25"]
    runner.run(MNISTTask(), argv(tmp_path / "straight"))
    crash_then_resume(MNISTTask(), argv(tmp_path / "crashed"), crash_at=5)
    straight, crashed = _rows(tmp_path / "straight"), _rows(tmp_path / "crashed")
    assert [r["round"] for r in crashed] == [0, 2, 4, 6, 8]
    assert [r["simulated_times"] for r in crashed] == [r["simulated_times"] for r in straight]
    assert crashed[-1]["simulated_time"] > 8 * 0.25
