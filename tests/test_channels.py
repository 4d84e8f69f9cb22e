"""Message channels: named, registered once per process, and checked between ranks."""
import re

import pytest
import torch

import cocol_dist as cd
from cocol_dist import channels
from harness import run_group


def test_names_are_registered_once_and_ids_follow_registration_order():
    a = channels.register("test channels a")
    b = channels.register("test channels b")
    assert b.id == a.id + 1 and a.tag(0) == a.id * channels.SLOTS and a.tag(63) + 1 == b.tag(0)
    with pytest.raises(ValueError, match="'test channels a' is already registered in this process"):
        channels.register("test channels a")
    with pytest.raises(ValueError, match="slot must be in 0..63"):
        a.tag(64)
    with pytest.raises(ValueError, match="non-empty string"):
        channels.register("")


def test_numbered_channels_and_plain_integers():
    first = channels.register_numbered("test numbered")
    second = channels.register_numbered("test numbered")
    assert (first.name, second.name) == ("test numbered 0", "test numbered 1")
    raw = channels.as_channel(3_000_000)
    assert raw.id == 3_000_000 and raw.name == "channel 3000000" and channels.as_channel(raw) is raw
    with pytest.raises(ValueError, match="integer channel 5 would share the tags of registered channels"):
        channels.as_channel(5)


def test_every_optimizer_registers_its_own_pair_of_channels():
    def build(**kw):
        return cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(2, 1))], algorithm="dsgd",
                                         topology=cd.topology.ring(2), network=cd.SimNetwork(2), **kw)
    opt = build(channel="test policy")
    assert opt.channel.name == "test policy" and opt.monitor_channel.name == "test policy monitor"
    with pytest.raises(ValueError, match="'test policy' is already registered"):
        build(channel="test policy")
    default = build()
    assert re.fullmatch(r"optimizer \d+", default.channel.name)


def _one_dsgd_step(rank, n, fault):
    """One gloo exchange of a two-robot team; rank 1 names its channel differently ("name"), or sends
    headers with another channel's fingerprint after a correct hello ("fingerprint")."""
    from cocol_dist import network
    if rank == 1 and fault == "fingerprint":
        good = network.pack_header
        network.pack_header = lambda *a, fingerprint=0, **k: good(*a, fingerprint=fingerprint ^ 1, **k)
    theta = torch.nn.Parameter(torch.ones(4))
    name = f"policy of rank {rank}" if fault == "name" else None  # the same id, another name
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1, channel=name)
    opt.zero_grad()
    theta.sum().backward()
    opt.step()


@pytest.mark.parametrize("fault,expected", [
    ("name", r"rank 0 and rank 1 registered different message channels as id \d+: 'policy of rank 0' here"),
    ("fingerprint", r"rank 0 and rank 1 registered different message channels as id \d+ \('optimizer \d+' here\)"),
])
def test_ranks_whose_channels_differ_by_name_are_stopped_naming_the_channel(fault, expected):
    """At the hello when the names differ; at the header when only a message names another channel."""
    errors = run_group(_one_dsgd_step, 2, fault, timeout=60, comm_timeout=5, expect_failure=True)
    name, msg = errors[0]
    assert name == "MessageMismatch", (name, msg)
    assert re.search(expected, msg), msg
