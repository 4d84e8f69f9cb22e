"""DecentralizedOptimizer as a torch.optim.Optimizer: resume, schedulers, param groups, clear errors."""
import copy

import pytest
import torch

import cocol_dist as cd
from harness import run_group
from workers import least_squares_run

N = 4
RESUME_CASES = {
    "cocol": {"local_steps": 3, "inner": "adam", "reset_inner": False},  # Adam moments must survive
    "dinno": {"local_steps": 2},
    "dsgt": {},
    "kgt": {"local_steps": 3},
    "dsgd": {"inner": "sgd", "inner_options": {"momentum": 0.9}},
    "allreduce": {},
}


def _interrupted_and_straight(rank, n, phase, saved):
    out = {}
    for alg, opts in RESUME_CASES.items():
        cfg = {"algorithm": alg, "lr": 0.05, "rounds": 9, "options": opts, "topology": "random-varying"}
        if phase == "straight":
            out[alg] = least_squares_run(rank, n, cfg)["snapshots"][-1]
        elif phase == "first":
            # stop in the middle of a round (7 steps), keep what a user would save
            res = least_squares_run(rank, n, {**cfg, "stop_after": 7})
            out[alg] = {"theta": res["theta"], "optimizer": res["optimizer"]}
        else:
            out[alg] = least_squares_run(rank, n, {**cfg, "resume": saved[rank][alg]})["snapshots"][-1]
    return out


def test_state_dict_round_trip_resumes_the_same_trajectory_in_fresh_processes():
    straight = run_group(_interrupted_and_straight, N, "straight", None, timeout=120)
    saved = run_group(_interrupted_and_straight, N, "first", None, timeout=120)
    saved = [torch.load(_roundtrip(s), weights_only=False) for s in saved]  # through a real file
    resumed = run_group(_interrupted_and_straight, N, "second", saved, timeout=120)
    for rank in range(N):
        for alg in RESUME_CASES:
            assert torch.allclose(resumed[rank][alg], straight[rank][alg], atol=1e-13, rtol=0), alg


def _roundtrip(obj):
    import io
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return buf


def _scheduled(rank, n):
    # One robot, DSGD with SGD inner: θ after each step must follow the scheduler's lr exactly.
    theta = torch.nn.Parameter(torch.ones(3, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 0.5 ** step)
    values = []
    for _ in range(4):
        opt.zero_grad()
        theta.sum().backward()  # gradient of ones
        opt.step()
        sched.step()
        values.append(float(theta[0]))
    return values, opt.param_groups[0]["lr"]


def test_lr_scheduler_drives_the_local_steps():
    values, lr = run_group(_scheduled, 1)[0]
    expected, x = [], 1.0
    for k in range(4):
        x -= 0.1 * 0.5 ** k
        expected.append(x)
    assert values == pytest.approx(expected, abs=1e-15)
    assert lr == pytest.approx(0.1 * 0.5 ** 4)


def _groups(rank, n):
    a = torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))
    b = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([{"params": [a], "lr": 0.1}, {"params": [b], "lr": 0.01}],
                                    algorithm="cocol", topology=cd.topology.ring(n), inner="sgd", mu=0.0)
    opt.zero_grad()
    (a.sum() + b.sum()).backward()
    opt.step()
    return a.detach().clone(), b.detach().clone(), opt.numel, a.data_ptr() - opt.flat.data_ptr()


def test_param_groups_keep_their_own_learning_rates_in_one_flat_buffer():
    a, b, numel, offset = run_group(_groups, 1)[0]
    assert torch.allclose(a, torch.full((2,), -0.1, dtype=torch.float64))
    assert torch.allclose(b, torch.full((3,), -0.01, dtype=torch.float64))
    assert numel == 5 and offset == 0  # parameters live in the optimizer's flat buffer


def _errors(rank, n):
    def p():
        return [torch.nn.Parameter(torch.zeros(3))]

    ring = cd.topology.ring(n)
    cases = {
        "unknown algorithm": lambda: cd.DecentralizedOptimizer(p(), algorithm="adamw", topology=ring),
        "size": lambda: cd.DecentralizedOptimizer(p(), topology=cd.topology.ring(n + 1)),
        "disconnected": lambda: cd.DecentralizedOptimizer(p(), topology=_two_pairs()),
        "lr": lambda: cd.DecentralizedOptimizer(p(), topology=ring, lr=0.0),
        "negative mu": lambda: cd.DecentralizedOptimizer(p(), topology=ring, mu=-1.0),
        "local_steps": lambda: cd.DecentralizedOptimizer(p(), topology=ring, local_steps=0),
        "unknown hyperparameter": lambda: cd.DecentralizedOptimizer(p(), algorithm="dsgt", topology=ring, mu=0.1),
        "no topology": lambda: cd.DecentralizedOptimizer(p(), algorithm="cocol"),
        "inner": lambda: cd.DecentralizedOptimizer(p(), topology=ring, inner="lbfgs"),
        "tracking option": lambda: cd.DecentralizedOptimizer(p(), topology=ring, tracking_gradient="sometimes"),
    }
    messages = {}
    for name, make in cases.items():
        try:
            make()
            messages[name] = None
        except Exception as exc:  # noqa: BLE001 - the test inspects type and message
            messages[name] = (type(exc).__name__, str(exc))
    # errors raised by step()
    theta = torch.nn.Parameter(torch.zeros(3))
    opt = cd.DecentralizedOptimizer([theta], topology=ring, tracking_gradient="fresh")
    messages["fresh without closure"] = _raises(lambda: (theta.sum().backward(), opt.step()))
    opt2 = cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(3))], topology=ring)
    messages["no gradient"] = _raises(opt2.step)
    model = torch.nn.Linear(2, 1)
    opt3 = cd.DecentralizedOptimizer(model.parameters(), topology=ring)
    model.weight.data = torch.zeros(1, 2)
    model(torch.ones(1, 2)).sum().backward()
    messages["moved"] = _raises(opt3.step)
    return messages


def _raises(fn):
    try:
        fn()
    except Exception as exc:  # noqa: BLE001
        return type(exc).__name__, str(exc)
    return None


def _two_pairs():
    import networkx as nx
    g = nx.Graph()
    g.add_nodes_from(range(4))
    g.add_edges_from([(0, 1), (2, 3)])
    return g


def test_bad_input_gets_one_clear_error():
    m = run_group(_errors, 4)[0]
    expect = {
        "unknown algorithm": ("ValueError", "unknown algorithm 'adamw'"),
        "size": ("TopologyError", "5 nodes but world size is 4"),
        "disconnected": ("TopologyError", "disconnected (components: [[0, 1], [2, 3]])"),
        "lr": ("ValueError", "lr must be a positive number, got 0.0"),
        "negative mu": ("ValueError", "cocol: mu must be >= 0, got -1.0"),
        "local_steps": ("ValueError", "local_steps must be an integer >= 1"),
        "unknown hyperparameter": ("TypeError", "unknown hyperparameter(s) ['mu'] for algorithm 'dsgt'"),
        "no topology": ("TopologyError", "a topology is required"),
        "inner": ("ValueError", "unknown inner optimizer 'lbfgs'"),
        "tracking option": ("ValueError", "tracking_gradient must be one of ['reuse', 'fresh']"),
        "fresh without closure": ("RuntimeError", "tracking_gradient='fresh' evaluates a gradient"),
        "no gradient": ("RuntimeError", "step() found no gradients"),
        "moved": ("RuntimeError", "no longer lives in the optimizer's flat buffer"),
    }
    for case, (kind, text) in expect.items():
        assert m[case] is not None, f"{case}: no error raised"
        assert m[case][0] == kind and text in m[case][1], (case, m[case])


def test_load_state_dict_rejects_a_checkpoint_of_another_configuration():
    def worker(rank, n):
        theta = torch.nn.Parameter(torch.zeros(3))
        a = cd.DecentralizedOptimizer([theta], algorithm="cocol", topology=cd.topology.ring(n))
        b = cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(3))], algorithm="dinno",
                                      topology=cd.topology.ring(n))
        return _raises(lambda: b.load_state_dict(a.state_dict()))
    kind, msg = run_group(worker, 2)[0]
    assert kind == "ValueError" and "saved with algorithm='cocol', this optimizer has algorithm='dinno'" in msg


def _fresh_first_step(rank, n):
    # Successive closure calls return gradients 1, 2, 3, ...: the first local step must use the
    # step's own gradient (1), while g⁰ comes from the extra closure call (2).
    theta = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], topology=cd.topology.ring(n), tracking_gradient="fresh",
                                    inner="sgd", lr=1.0, mu=0.0, local_steps=5)
    calls = []

    def closure():
        calls.append(len(calls) + 1)
        theta.grad = torch.full_like(theta, float(calls[-1]))
        return 0.0
    opt.step(closure)
    return float(theta), list(calls), opt.algorithm.g_anchor.item()


def test_fresh_mode_keeps_the_steps_own_gradient_for_the_first_local_step():
    theta, calls, g0 = run_group(_fresh_first_step, 1)[0]
    assert calls == [1, 2]
    assert g0 == 2.0
    assert theta == -1.0  # direction = g (1) + y⁰ − g⁰ (0) + μ·0


def _no_inner(rank, n):
    return _raises(lambda: cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(2))], algorithm="dsgt",
                                                     topology=cd.topology.ring(n), inner="adam"))


def test_dsgt_refuses_an_inner_optimizer():
    kind, msg = run_group(_no_inner, 1)[0]
    assert kind == "ValueError" and "dsgt takes no inner optimizer" in msg


def _resume_with_schedule(rank, n, saved):
    theta = torch.nn.Parameter(torch.ones(2, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 0.5 ** k)
    if saved is not None:
        theta.data.copy_(saved["theta"])
        opt.load_state_dict(saved["opt"])
        sched.load_state_dict(saved["sched"])
    out = []
    for _ in range(3):
        opt.zero_grad()
        theta.sum().backward()
        opt.step()
        sched.step()
        out.append(float(theta[0]))
    return out, {"theta": theta.detach().clone(), "opt": opt.state_dict(), "sched": sched.state_dict()}


def test_a_scheduler_keeps_driving_the_steps_after_load_state_dict():
    first, saved = run_group(_resume_with_schedule, 1, None)[0]
    resumed, _ = run_group(_resume_with_schedule, 1, saved)[0]
    # lr 0.1·0.5^k continues at k = 3, 4, 5 after the resume
    assert resumed[0] == pytest.approx(first[-1] - 0.1 * 0.5 ** 3, abs=1e-15)
    assert resumed[2] == pytest.approx(first[-1] - 0.1 * (0.5 ** 3 + 0.5 ** 4 + 0.5 ** 5), abs=1e-15)


def _more_errors(rank, n):
    ring = cd.topology.ring(n)

    def p():
        return [torch.nn.Parameter(torch.zeros(3))]

    cases = {
        "rho": lambda: cd.DecentralizedOptimizer(p(), algorithm="dinno", topology=ring, rho=0.0),
        "rho_scaling": lambda: cd.DecentralizedOptimizer(p(), algorithm="dinno", topology=ring, rho_scaling=-1.0),
        "outer_lr": lambda: cd.DecentralizedOptimizer(p(), algorithm="kgt", topology=ring, outer_lr=0.0),
        "tracking elsewhere": lambda: cd.DecentralizedOptimizer(p(), algorithm="dinno", topology=ring,
                                                                tracking_gradient="fresh"),
        "allreduce weights": lambda: cd.DecentralizedOptimizer(p(), algorithm="allreduce", topology=ring,
                                                               weights=cd.topology.metropolis_weights),
        "no parameters": lambda: cd.DecentralizedOptimizer([], topology=ring),
        "mixed dtypes": lambda: cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(2)),
                                                          torch.nn.Parameter(torch.zeros(2, dtype=torch.float64))],
                                                         topology=ring),
        "inner options": lambda: cd.DecentralizedOptimizer(p(), topology=ring, inner_options={"momentum": 0.9}),
        "not ours": lambda: cd.DecentralizedOptimizer(p(), topology=ring).load_state_dict(
            torch.optim.SGD(p(), lr=0.1).state_dict()),
    }
    return {name: _raises(make) for name, make in cases.items()}


def test_more_bad_input_gets_one_clear_error():
    m = run_group(_more_errors, 3)[0]
    expect = {
        "rho": ("ValueError", "dinno: rho must be > 0"),
        "rho_scaling": ("ValueError", "dinno: rho_scaling must be > 0"),
        "outer_lr": ("ValueError", "kgt: outer_lr must be > 0"),
        "tracking elsewhere": ("TypeError", "tracking_gradient applies to cocol only"),
        "allreduce weights": ("ValueError", "it takes no weights="),
        "no parameters": ("ValueError", "empty parameter list"),
        "mixed dtypes": ("ValueError", "all parameters must share one dtype and device"),
        "inner options": ("TypeError", "inner optimizer 'adam' rejected inner_options"),
        "not ours": ("ValueError", "not a DecentralizedOptimizer state_dict"),
    }
    for case, (kind, text) in expect.items():
        assert m[case] is not None, f"{case}: no error raised"
        assert m[case][0] == kind and text in m[case][1], (case, m[case])


def test_an_optimizer_before_init_says_to_call_init():
    import subprocess
    import sys
    code = ("import torch, cocol_dist as cd\n"
            "try:\n    cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(2))], topology=cd.topology.ring(1))\n"
            "except Exception as e:\n    print(type(e).__name__, e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout
    assert "call cocol_dist.init() before building an optimizer" in out


def _frozen_and_trainable(rank, n, freeze_midway=False):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 1))
    for p in model[0].parameters():
        p.requires_grad_(False)
    frozen = [p.detach().clone() for p in model[0].parameters()]
    opt = cd.DecentralizedOptimizer(model.parameters(), algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1,
                                    inner="adamw", inner_options={"weight_decay": 0.1})
    x = torch.randn(8, 4, generator=torch.Generator().manual_seed(rank))
    for k in range(5):
        if freeze_midway and k == 3:
            model[2].bias.requires_grad_(False)
        opt.zero_grad()
        model(x).pow(2).mean().backward()
        opt.step()
    return {"unchanged": all(torch.equal(a, b) for a, b in zip(frozen, model[0].parameters())),
            "stats": opt.stats()}


def test_frozen_parameters_are_neither_updated_nor_sent_as_in_torch_optim():
    # torch.optim's contract, checked on AdamW with weight decay: a parameter without a gradient stays put
    reference = torch.nn.Linear(4, 3)
    for p in reference.parameters():
        p.requires_grad_(False)
    before = [p.detach().clone() for p in reference.parameters()]
    head = torch.nn.Parameter(torch.ones(3))
    adamw = torch.optim.AdamW(list(reference.parameters()) + [head], lr=0.1, weight_decay=0.1)
    head.sum().backward()
    adamw.step()
    assert all(torch.equal(a, b) for a, b in zip(before, reference.parameters()))
    results = run_group(_frozen_and_trainable, 3)
    trainable = 3 * 1 + 1  # the second layer; the first (4·3 + 3 entries) is frozen
    for r in results:
        assert r["unchanged"]
        assert r["stats"]["numel"] == trainable
        assert r["stats"]["payload_bytes_sent"] == 5 * 2 * 8 * ((trainable * 4 + 7) // 8)


def test_changing_requires_grad_after_construction_is_a_clear_error():
    errors = run_group(_frozen_and_trainable, 3, True, comm_timeout=5, expect_failure=True)
    name, msg = errors[0]
    assert name == "RuntimeError" and "rank 0, round 3: 1 parameter(s) changed requires_grad" in msg


def _batchnorm(rank, n, mix):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))
    opt = cd.DecentralizedOptimizer(model.parameters(), algorithm="dsgd", topology=cd.topology.complete(n), lr=0.05,
                                    buffers=model if mix else None)
    x = torch.randn(16, 2, generator=torch.Generator().manual_seed(rank)) + 3.0 * rank  # each robot its own data
    for _ in range(4):
        opt.zero_grad()
        model(x).pow(2).mean().backward()
        opt.step()
    model.eval()
    probe = torch.linspace(-1, 1, 10).reshape(5, 2)
    return {"mean": model[1].running_mean.clone(), "var": model[1].running_var.clone(), "out": model(probe).detach(),
            "batches": int(model[1].num_batches_tracked), "stats": opt.stats()}


def test_batchnorm_statistics_are_mixed_with_buffers_and_stay_local_without():
    local = run_group(_batchnorm, 3, False)
    mixed = run_group(_batchnorm, 3, True)
    # without buffers=: identical weights (complete graph, exact average) but different running means
    assert not torch.allclose(local[0]["mean"], local[2]["mean"], atol=0.1)
    # with buffers=model: every robot holds the same statistics, hence the same eval-mode predictions
    for r in mixed[1:]:
        assert torch.equal(r["mean"], mixed[0]["mean"]) and torch.equal(r["var"], mixed[0]["var"])
        assert torch.allclose(r["out"], mixed[0]["out"], atol=1e-6)
        assert r["batches"] == 4  # integer counters stay local
    # the statistics travel as algorithm traffic: 8 floats (mean and var of 4 features) per round and neighbour
    extra = mixed[0]["stats"]["bytes_sent"] - local[0]["stats"]["bytes_sent"]
    assert extra == 4 * 2 * (8 * 4 + 48)


def test_buffers_without_floating_point_tensors_are_refused():
    theta = torch.nn.Parameter(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="no floating-point buffers"):
        cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(2), lr=0.1,
                                  network=cd.SimNetwork(2), buffers=[torch.zeros(3, dtype=torch.long)])


def _sim_cocol(n=3):
    theta = torch.nn.Parameter(torch.ones(n, 4, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm="cocol", topology=cd.topology.ring(n), lr=0.1,
                                    network=cd.SimNetwork(n))
    for _ in range(3):
        opt.zero_grad()
        (theta ** 2).sum().backward()
        opt.step()
    return theta, opt


def test_a_checkpoint_missing_an_entry_is_a_value_error_naming_it():
    _, opt = _sim_cocol()
    state = opt.state_dict()
    del state["decentralized"]["steps"], state["decentralized"]["bytes"]
    with pytest.raises(ValueError, match=r"rank 0: checkpoint's 'decentralized' entry lacks \['steps', 'bytes'\]"):
        opt.load_state_dict(state)


def _legacy_checkpoint(rank, n):
    """A one-robot checkpoint as saved before the team model: per-robot tensors (d,), the ByteCounter's
    own state, must resume to the same trajectory as the uninterrupted run."""
    def build():
        theta = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
        return theta, cd.DecentralizedOptimizer([theta], algorithm="cocol", topology=cd.topology.ring(n), lr=0.1)

    def run(theta, opt, steps):
        for _ in range(steps):
            opt.zero_grad()
            ((theta - rank) ** 2).sum().backward()
            opt.step()
    theta, opt = build()
    run(theta, opt, 4)
    state = copy.deepcopy(opt.state_dict())
    saved_theta = theta.detach().clone()
    run(theta, opt, 4)
    extra = state["decentralized"]
    extra["algorithm_state"] = {k: None if v is None else v.reshape(-1) for k, v in extra["algorithm_state"].items()}
    for entry in extra["inner"]["state"].values():
        entry.update({k: v.reshape(-1) for k, v in entry.items() if v.dim() == 2})
    extra["bytes"] = extra["bytes"]["robots"][0]
    again, resumed = build()
    again.data.copy_(saved_theta)
    resumed.load_state_dict(state)
    run(again, resumed, 4)
    return torch.equal(again, theta), resumed.stats()["bytes_sent"] == opt.stats()["bytes_sent"]


def test_a_one_robot_checkpoint_from_before_the_team_model_resumes():
    assert run_group(_legacy_checkpoint, 2) == [(True, True), (True, True)]
