"""Compressed messages end to end: error feedback reaches the exact team optimum where plain compression
stalls, the simulated network walks gloo's trajectories, settings and non-finite values are caught, and
checkpoints carry the public copies."""
import math

import pytest
import torch

import cocol_dist as cd
from cocol_dist.compression import parse_one
from cocol_dist.network import HEADER_BYTES, HELLO_BYTES
from cocol_dist.quadratic import LeastSquares
from harness import run_group
from workers import least_squares_run, make_topology

N = 6
DIM = 20
CASES = {"cocol": ({"local_steps": 2, "mu": 0.3, "inner": "sgd"}, 0.1), "dsgt": ({}, 0.1),
         "kgt": ({"local_steps": 3}, 0.05)}


def simulate(alg, options, lr, rounds, kind="random-varying", n=N, snapshot=False, stop_after=None, resume=None,
             **compression):
    problem = LeastSquares.random(n, dim=DIM)
    theta = torch.nn.Parameter(torch.zeros(n, DIM, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm=alg, topology=make_topology(kind, n), lr=lr,
                                    network=cd.SimNetwork(n), **options, **compression)
    if resume is not None:
        theta.data.copy_(resume["theta"])
        opt.load_state_dict(resume["optimizer"])
    snapshots = []
    while opt.round < rounds and (stop_after is None or opt.round < stop_after):
        opt.zero_grad()
        sum(problem.loss(i, theta[i]) for i in range(n)).backward()
        opt.step()
        if snapshot and opt.round_completed:
            snapshots.append(theta.detach().clone())
    error = float((theta.detach() - problem.optimum()).norm(dim=1).max() / problem.optimum().norm())
    return error, opt, snapshots, theta


@pytest.mark.parametrize("alg", sorted(CASES))
def test_error_feedback_reaches_the_exact_optimum_on_a_resampled_graph_and_plain_top_k_stalls(alg):
    options, lr = CASES[alg]
    with_ef, opt, _, _ = simulate(alg, options, lr, 320, compression="topk:0.1", consensus_step=0.3)
    without, _, _, _ = simulate(alg, options, lr, 320, compression="topk:0.1", error_feedback=False)
    assert opt.error_feedback and set(opt.stats()["compression"].split()) == {"theta=topk:0.1", "y=topk:0.1"}
    assert with_ef < 1e-6, with_ef
    assert without > 1e-2, without


def test_error_feedback_on_a_static_ring_sends_a_fraction_of_the_bytes():
    error, opt, _, _ = simulate("cocol", CASES["cocol"][0], 0.1, 320, kind="ring", compression="topk:0.1",
                                consensus_step=0.3)
    assert error < 1e-3  # converging (the exact limit is the resampled-graph test's)
    s = opt.stats()
    k = math.ceil(0.1 * DIM)
    message = 2 * (8 * math.ceil((4 * k + math.ceil(k * 5 / 8)) / 8)) + HEADER_BYTES  # two aligned streams
    assert s["bytes_sent"] == 320 * N * 2 * message  # a ring never resyncs after the first round
    assert s["uncompressed_bytes_sent"] == 320 * N * 2 * (2 * DIM * 8 + HEADER_BYTES)
    assert s["compression_ratio"] == pytest.approx(s["uncompressed_bytes_sent"] / s["bytes_sent"])


def test_dinno_with_error_feedback_still_learns_the_team_optimum():
    opts = {"local_steps": 2, "inner": "sgd", "rho": 0.5, "rho_scaling": 1.0}
    exact, _, _, _ = simulate("dinno", opts, 0.05, 300, kind="ring")
    compressed, _, _, _ = simulate("dinno", opts, 0.05, 300, kind="ring", compression="topk:0.5",
                                   consensus_step=1.0)
    assert exact < 1e-6 and compressed < 1e-5, (compressed, exact)


SIM_GLOO = [("cocol", {"local_steps": 2, "mu": 0.3}, {"compression": "topk:0.1", "consensus_step": 0.3}),
            ("dsgt", {}, {"compression": "qsgd:4", "error_feedback": False}),
            ("kgt", {"local_steps": 2}, {"compression": "theta=randk:0.2,y=sign", "consensus_step": 0.5}),
            ("dinno", {"inner": "sgd"}, {"compression": "qsgd:3:tensor"})]
ROUNDS = 12


def _gloo(rank, n):
    out = {}
    for alg, opts, compression in SIM_GLOO:
        out[alg] = least_squares_run(rank, n, {"algorithm": alg, "lr": 0.1, "rounds": ROUNDS,
                                               "topology": "random-varying",
                                               "options": {**opts, **compression}, "problem": {"dim": DIM}})
    return out


def test_sim_and_gloo_walk_identical_trajectories_and_count_identical_bytes_with_compression():
    gloo = run_group(_gloo, 5, timeout=150)
    for alg, opts, compression in SIM_GLOO:
        _, opt, snapshots, _ = simulate(alg, {**opts, **compression}, 0.1, ROUNDS, n=5, snapshot=True)
        real = torch.stack([torch.stack(r[alg]["snapshots"]) for r in gloo], dim=1)
        assert torch.equal(torch.stack(snapshots), real), (alg, (torch.stack(snapshots) - real).abs().max())
        assert [c.summary()["bytes_sent"] for c in opt.counter.robots] == \
            [r[alg]["stats"]["bytes_sent"] for r in gloo], alg
        assert gloo[0][alg]["stats"]["compression_ratio"] > 1.5, alg


def test_resume_with_error_feedback_repeats_the_uninterrupted_run():
    kw = dict(compression="topk:0.1", consensus_step=0.3)
    _, _, straight, _ = simulate("cocol", CASES["cocol"][0], 0.1, 30, snapshot=True, **kw)
    _, opt, first, theta = simulate("cocol", CASES["cocol"][0], 0.1, 30, snapshot=True, stop_after=13, **kw)
    state = {"theta": theta.detach().clone(), "optimizer": opt.state_dict()}
    assert state["optimizer"]["decentralized"]["compression"]["codecs"]  # the public copies are saved
    _, _, rest, _ = simulate("cocol", CASES["cocol"][0], 0.1, 30, snapshot=True, resume=state, **kw)
    assert torch.equal(torch.stack(first + rest), torch.stack(straight))
    _, other, _, _ = simulate("cocol", CASES["cocol"][0], 0.1, 1, compression="topk:0.2")
    with pytest.raises(ValueError, match=r"compression settings \[cocol theta=topk:0.1"):
        other.load_state_dict(state["optimizer"])


def _configured(rank, n, spec_for_rank):
    theta = torch.nn.Parameter(torch.ones(8))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1,
                                    compression=spec_for_rank(rank))
    for _ in range(3):
        opt.zero_grad()
        theta.sum().backward()
        opt.step()
    return opt.stats()


def test_ranks_configured_differently_are_stopped_naming_both_settings():
    errors = run_group(_configured, 3, lambda r: "qsgd:8" if r == 1 else "topk:0.5", comm_timeout=5,
                       expect_failure=True)
    name, msg = errors[0]
    assert name == "MessageMismatch"
    assert "rank 0 and rank 1 are configured differently" in msg
    assert "theta=topk:0.5" in msg and "theta=qsgd:8" in msg


def test_hello_is_counted_once_per_neighbour_apart_from_the_algorithm_bytes():
    stats = run_group(_configured, 3, lambda r: "fp16")
    per_message = HEADER_BYTES + 8 * math.ceil(2 * 8 / 8)
    for s in stats:
        assert s["bytes_sent"] == 3 * 2 * per_message
    assert HELLO_BYTES == 256


def _nan(rank, n, spec):
    theta = torch.nn.Parameter(torch.ones(6))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1,
                                    compression=spec)
    for k in range(4):
        opt.zero_grad()
        (theta.sum() * (float("inf") if (k == 2 and rank == 1) else 1.0)).backward()
        opt.step()


@pytest.mark.parametrize("spec", ["qsgd:8", "topk:0.5", "fp16"])
def test_non_finite_values_stop_the_sender_and_its_neighbours_naming_it(spec):
    errors = run_group(_nan, 3, spec, comm_timeout=10, timeout=40, expect_failure=True)
    assert errors[1][0] == "NonFiniteMessage" and "rank 1, round 2: non-finite values in ['theta']" in errors[1][1]
    for r in (0, 2):
        assert errors[r][0] == "NonFiniteMessage" and "neighbour rank 1 sent non-finite values" in errors[r][1]


def test_fp16_overflow_is_refused_not_sent_as_inf():
    codec_spec = parse_one("fp16")
    buf = codec_spec.encode(torch.tensor([1e6]), 0)
    assert torch.isinf(codec_spec.decode(buf, 1, 0, torch.float32)).all()  # what the check guards against
    errors = run_group(_big, 2, comm_timeout=10, timeout=40, expect_failure=True)
    assert errors[0][0] == "NonFiniteMessage" and "16-bit cast overflowed" in errors[0][1]


def _big(rank, n):
    theta = torch.nn.Parameter(torch.full((4,), 1e6 if rank == 0 else 1.0))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1,
                                    compression="fp16", error_feedback=False)
    opt.zero_grad()
    theta.sum().backward()
    opt.step()


def test_bad_settings_are_refused_at_construction():
    theta = torch.nn.Parameter(torch.zeros(2, 3))

    def make(**kw):
        return cd.DecentralizedOptimizer([theta], algorithm="cocol", topology=cd.topology.ring(2), lr=0.1,
                                         network=cd.SimNetwork(2), **kw)

    with pytest.raises(ValueError, match="unknown compressor 'zip'"):
        make(compression="zip")
    with pytest.raises(ValueError, match=r"consensus_step must be in \(0, 1\]"):
        make(compression="topk:0.1", consensus_step=1.5)
    with pytest.raises(ValueError, match="consensus_step applies to error feedback only"):
        make(compression="qsgd:8", error_feedback=False, consensus_step=0.5)
    assert not make(compression="paper").error_feedback  # the reference ran without
    assert make(compression="qsgd:8").error_feedback and not make().error_feedback


GLOO_RESUME = {"dsgt": {"compression": "topk:0.2", "consensus_step": 0.5},
               "cocol": {"local_steps": 2, "compression": "theta=qsgd:4,y=sign"}}


def _interrupted_and_straight(rank, n, phase, saved):
    out = {}
    for alg, opts in GLOO_RESUME.items():
        cfg = {"algorithm": alg, "lr": 0.05, "rounds": 9, "options": opts, "topology": "random-varying"}
        if phase == "straight":
            out[alg] = least_squares_run(rank, n, cfg)["snapshots"]
        elif phase == "first":  # stop in the middle of a round, keep what a user would save
            res = least_squares_run(rank, n, {**cfg, "stop_after": 5})
            out[alg] = {"theta": res["theta"], "optimizer": res["optimizer"]}
        else:
            out[alg] = least_squares_run(rank, n, {**cfg, "resume": saved[rank][alg]})["snapshots"]
    return out


def test_a_gloo_team_resumed_from_checkpoints_repeats_the_compressed_run_exactly():
    import io
    straight = run_group(_interrupted_and_straight, 4, "straight", None, timeout=120)
    saved = run_group(_interrupted_and_straight, 4, "first", None, timeout=120)
    for s in saved:  # the neighbours' public copies travel through a real file
        assert s["dsgt"]["optimizer"]["decentralized"]["compression"]["codecs"]
    saved = [torch.load(io.BytesIO(_serialized(s)), weights_only=False) for s in saved]
    resumed = run_group(_interrupted_and_straight, 4, "second", saved, timeout=120)
    for rank in range(4):
        for alg in GLOO_RESUME:
            n = len(resumed[rank][alg])
            assert torch.equal(torch.stack(resumed[rank][alg]), torch.stack(straight[rank][alg][-n:])), alg


def _serialized(obj) -> bytes:
    import io
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()
