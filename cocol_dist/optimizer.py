"""`DecentralizedOptimizer`: a drop-in `torch.optim.Optimizer` whose step is one local step of a
decentralized algorithm; the algorithm decides when a communication round happens.

The model's parameters live in one (R, d) buffer (`flat.py`), the R robots of this process along dim 0,
so the algorithms work on one vector θ per robot and a message is one buffer. Nothing here asks which
backend runs: both hand back the same plan, inbox and counter types (`exchange.py`).
"""
from __future__ import annotations

from typing import Callable, Dict, Iterable, Optional

import psutil
import torch

from . import channels
from . import compression as comp
from . import topology as topo
from .algorithms import ALGORITHMS, Algorithm
from .channels import Channel
from .codec import CodecSet, suggested_consensus_step
from .exchange import ALGORITHM, MONITOR, Inbox, Network, RoundPlan
from .flat import FlatParameters
from .mixing import Uniform
from .network import HEADER_BYTES, ProcessGroupNetwork
from .rounds import RoundPlanner

INNER_OPTIMIZERS = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW, "sgd": torch.optim.SGD}
_default_network: Optional[ProcessGroupNetwork] = None


def default_network() -> ProcessGroupNetwork:
    """The network over the default process group, shared by every optimizer of this process
    (it holds no per-group state but rank, size and reusable buffers)."""
    global _default_network
    import torch.distributed as dist
    if (_default_network is None or not dist.is_initialized()
            or (_default_network.rank, _default_network.world_size) != (dist.get_rank(), dist.get_world_size())):
        _default_network = ProcessGroupNetwork()
    return _default_network


class DecentralizedOptimizer(torch.optim.Optimizer):
    """Run one robot's side of CoCoL, DiNNO, DSGT, K-GT, DSGD or an all-reduce baseline.

    Args:
        params: the model's parameters (or param groups; each group may have its own `lr`).
        algorithm: "cocol", "dinno", "dsgt", "kgt", "dsgd" or "allreduce".
        topology: a networkx graph on nodes 0..N-1 (static) or a callable `round -> graph`.
        lr: step size of the local steps (Adam/SGD learning rate; DSGT's α; K-GT's γ).
        inner: local optimizer for the local steps, "adam", "adamw" or "sgd" (algorithm default).
        inner_options: extra keyword arguments for the inner optimizer (betas, momentum, ...).
        reset_inner: start the inner optimizer afresh every round (the reference code does for CoCoL
            and DiNNO), or keep its moments across rounds.
        weights: mixing rule `graph -> N×N matrix`; Metropolis–Hastings by default.
        tracking_gradient: CoCoL only, "reuse" (default) or "fresh" (needs `step(closure)`).
        network: the exchange backend; the default process group's by default.
        compression: how messages are encoded: a spec ("none", "fp16", "bf16", "qsgd:8", "topk:0.05",
            "randk:0.1", "sign", "paper"; see `cocol_dist.compression`), a `Compressor`, or a mapping
            {stream: spec} (streams: `cocol_dist.algorithms.ALGORITHMS[name].streams`).
        error_feedback: keep public copies so that biased compression still converges exactly
            (codec.py); default: on for every lossy compressor except "paper" (the reference ran without).
        consensus_step: γ of the error-feedback mixing x_i + γ Σ_j w_ij (x̂_j − x̂_i); default 1 for
            unbiased compressors, and a step that suits the compressor otherwise (docs/algorithms.md).
        compression_seed: seeds the compressors' random choices (every rank must pass the same).
        channel: the name of this optimizer's message channel (`cocol_dist.channels`); by default
            "optimizer k" for the k-th optimizer of the process, which every rank must then build in the
            same order.
        buffers: a module (or tensors) whose floating-point buffers (BatchNorm running statistics) are
            mixed with the round's weights after every round, as one more uncompressed message counted as
            algorithm traffic; by default buffers stay local (docs/porting.md).
        **hyperparameters: the algorithm's own (e.g. local_steps, mu, rho, rho_scaling, outer_lr).
    """

    def __init__(self, params: Iterable, algorithm: str = "cocol", topology=None, lr: float = 5e-3, *,
                 inner: Optional[str] = None, inner_options: Optional[dict] = None,
                 reset_inner: Optional[bool] = None, weights: Optional[Callable] = None,
                 network: Optional[Network] = None, tracking_gradient: Optional[str] = None,
                 compression: comp.CompressionSpec = None, error_feedback: Optional[bool] = None,
                 consensus_step: Optional[float] = None, compression_seed: int = 0,
                 buffers=None, channel: Optional[str] = None, **hyperparameters):
        if algorithm not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {algorithm!r}; choose one of {sorted(ALGORITHMS)}")
        cls = ALGORITHMS[algorithm]
        unknown = set(hyperparameters) - set(cls.hyperparameters)
        if unknown:
            raise TypeError(f"unknown hyperparameter(s) {sorted(unknown)} for algorithm {algorithm!r} "
                            f"(it takes lr and {sorted(cls.hyperparameters) or 'nothing else'})")
        defaults = {"lr": lr, **{k: h.default for k, h in cls.hyperparameters.items()}, **hyperparameters}
        super().__init__(params, defaults)
        self._check_hyperparameters(cls)

        self.network: Network = network if network is not None else default_network()
        self.rank, self.world_size = self.network.rank, self.network.world_size
        self.robots = len(self.network.ranks)  # R, the leading dim of every tensor: 1 (gloo) or N (simulated)
        self.stacked = self.network.stacked  # the model's parameters carry the robots along dim 0
        self.counter = self.network.new_counter()
        if cls.all_to_all:
            if weights is not None:
                raise ValueError(f"{algorithm} averages over all ranks with weights 1/N; it takes no weights=")
            self.planner = RoundPlanner(topo.complete(self.world_size), self.world_size, self.network.ranks,
                                        weights=Uniform())
        else:
            self.planner = RoundPlanner(topology, self.world_size, self.network.ranks, weights=weights)

        self._flatten_parameters()
        if cls.default_inner is None and (inner is not None or inner_options or reset_inner is not None):
            raise ValueError(f"{algorithm} takes no inner optimizer (its step is part of its equations)")
        self.inner_name = inner if inner is not None else cls.default_inner
        if self.inner_name is not None and self.inner_name not in INNER_OPTIMIZERS:
            raise ValueError(f"unknown inner optimizer {inner!r}; choose one of {sorted(INNER_OPTIMIZERS)}")
        self.reset_inner_each_round = cls.default_reset_inner if reset_inner is None else bool(reset_inner)
        self._inner_options = dict(inner_options or {})
        self._inner = self._make_inner()

        options = {} if tracking_gradient is None else {"tracking_gradient": tracking_gradient}
        if options and "tracking_gradient" not in cls.options:
            raise TypeError(f"tracking_gradient applies to cocol only, not {algorithm!r}")
        self.algorithm: Algorithm = cls(self, **options)
        self.algorithm_name = algorithm
        self._setup_buffers(buffers)
        self._setup_compression(cls, compression, error_feedback, consensus_step, compression_seed)
        self.round, self.local_step, self.steps, self.gradient_evaluations = 0, 0, 0, 0
        self._closure: Optional[Callable] = None
        # last, so that a construction that fails leaves no channel behind
        self.channel: Channel = (channels.register_numbered("optimizer") if channel is None
                                 else channels.register(channel))
        self.monitor_channel = channels.register(f"{self.channel.name} monitor")

    # -- construction helpers ---------------------------------------------------------------------
    def _check_hyperparameters(self, cls) -> None:
        for i, group in enumerate(self.param_groups):
            lr = group["lr"]
            if not isinstance(lr, (int, float)) or not lr > 0:
                raise ValueError(f"lr must be a positive number, got {lr!r} (param group {i})")
            for name, h in cls.hyperparameters.items():
                value = group[name]
                try:
                    ok = h.check(value)
                except (TypeError, ValueError):
                    ok = False
                if not ok:
                    raise ValueError(f"{cls.name}: {name} {h.requirement}, got {value!r} (param group {i})")
            if i and group.get("local_steps") != self.param_groups[0].get("local_steps"):
                raise ValueError("local_steps must be the same in every param group (rounds are global)")

    def _flatten_parameters(self) -> None:
        self._flat = FlatParameters(self.param_groups, self.robots, self.stacked)
        self.flat, self.numel, self._slices = self._flat.flat, self._flat.numel, self._flat.slices

    def _setup_buffers(self, buffers) -> None:
        if buffers is None:
            self._buffers, self.flat_buffers = [], None
            return
        tensors = list(buffers.buffers()) if isinstance(buffers, torch.nn.Module) else list(buffers)
        self._buffers = [b for b in tensors if torch.is_tensor(b) and b.is_floating_point()]
        if not self._buffers:
            raise ValueError("buffers= has no floating-point buffers to mix (integer counters such as "
                             "num_batches_tracked stay local)")
        if self.stacked:
            raise ValueError("buffers= is for gloo robots; a simulated team's StackedModel has no buffers")
        dtype, device = self._buffers[0].dtype, self._buffers[0].device
        if any(b.dtype != dtype or b.device != device for b in self._buffers):
            raise ValueError("every mixed buffer must share one dtype and device")
        self.flat_buffers = torch.cat([b.detach().reshape(-1) for b in self._buffers])
        offset = 0
        with torch.no_grad():
            for b in self._buffers:  # re-point, as the parameters: in-place updates land in the flat copy
                b.data = self.flat_buffers[offset:offset + b.numel()].view(b.shape)
                offset += b.numel()

    def _mix_buffers(self) -> None:
        if self.flat_buffers is None:
            return
        codec = self.codecs.buffers(self.flat_buffers.numel(), self.flat_buffers.dtype)
        (mixed,) = self.network.exchange([self.flat_buffers], self.plan(), self.counter, ALGORITHM, self.channel,
                                         codec=codec).mix()
        self.flat_buffers.copy_(mixed)

    def _setup_compression(self, cls, spec, error_feedback, consensus_step, seed) -> None:
        self.codecs = CodecSet(cls.name, cls.streams, spec, error_feedback, consensus_step, seed, self.flat.dtype,
                               self._flat.tensor_sizes, self.network.ranks,
                               buffers=0 if self.flat_buffers is None else self.flat_buffers.numel())
        # the settings as attributes, as before the CodecSet
        self.compressors, self.compression = self.codecs.compressors, self.codecs.text
        self.error_feedback, self.consensus_step = self.codecs.error_feedback, self.codecs.consensus_step
        self.compression_seed = seed

    def _make_inner(self):
        if self.inner_name is None:
            return None
        # One flat segment per param group, so per-group learning rates keep working.
        self._inner_tensors = [self.flat[..., s] for s in self._slices]
        groups = [{"params": [t], "lr": g["lr"]} for t, g in zip(self._inner_tensors, self.param_groups)]
        try:
            return INNER_OPTIMIZERS[self.inner_name](groups, **self._inner_options)
        except TypeError as exc:
            raise TypeError(f"inner optimizer {self.inner_name!r} rejected inner_options "
                            f"{self._inner_options}: {exc}") from None

    # -- the context algorithms see ---------------------------------------------------------------
    def _segments(self):
        # read the groups afresh: load_state_dict replaces the param_group dicts (schedulers follow them)
        return zip(self.param_groups, self._slices)

    def hp(self, name: str):
        """A hyperparameter's current value: a float, or a per-entry vector if param groups differ."""
        values = [g[name] for g in self.param_groups]
        if all(v == values[0] for v in values):
            return values[0]
        out = torch.empty_like(self.flat)
        for g, s in self._segments():
            out[..., s] = g[name]
        return out

    def inner_step(self, direction: torch.Tensor) -> None:
        for t, (g, s), inner_group in zip(self._inner_tensors, self._segments(), self._inner.param_groups):
            t.grad = direction[..., s]
            inner_group["lr"] = g["lr"]  # follow lr schedulers acting on our param_groups
        self._inner.step()
        for t in self._inner_tensors:
            t.grad = None

    def reset_inner(self) -> None:
        if self._inner is not None and self.reset_inner_each_round:
            self._inner.state.clear()

    def plan(self) -> RoundPlan:
        return self.planner.plan(self.round)

    def degree(self) -> torch.Tensor:
        """Each local robot's number of neighbours this round, an (R, 1) column like θ."""
        return self.plan().degrees(self.flat)

    def exchange(self, vectors) -> Inbox:
        """One message to each neighbour with the named (R, d) vectors {stream: tensor}; returns the Inbox."""
        names = tuple(vectors)
        return self.network.exchange(list(vectors.values()), self.plan(), self.counter, ALGORITHM, self.channel,
                                     codec=self.codecs.get(names))

    def fresh_gradient(self) -> torch.Tensor:
        if self._closure is None:
            raise RuntimeError(f"rank {self.rank}, round {self.round}: tracking_gradient='fresh' evaluates a "
                               "gradient at the mixed parameters: call opt.step(closure) with a closure that "
                               "zeroes the gradients, computes the loss on a fresh batch and calls backward()")
        with torch.enable_grad():
            self._closure()
        return self._gather_gradient(torch.empty_like(self.flat))  # keep the step's own gradient intact

    # -- torch.optim.Optimizer API ----------------------------------------------------------------
    def _gather_gradient(self, out: Optional[torch.Tensor] = None) -> torch.Tensor:
        out = self._flat.gather_gradient(self._flat.grad if out is None else out, self.rank, self.round)
        self.gradient_evaluations += 1
        return out

    @torch.no_grad()
    def step(self, closure: Optional[Callable] = None):
        """One local step on the gradient in `.grad`; communicates when the algorithm's round ends.

        With a closure, it is called first (as in torch.optim) and again whenever the algorithm needs a
        fresh gradient (CoCoL's tracking_gradient="fresh")."""
        loss = None
        self._closure = closure
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        grad = self._gather_gradient()
        alg, theta = self.algorithm, self.flat
        if self.local_step == 0:
            alg.on_round_start(theta, grad)
        alg.local_update(theta, grad)
        self.local_step += 1
        self.steps += 1
        if self.local_step == alg.steps_per_round():
            alg.on_round_end(theta)
            self._mix_buffers()
            self._check_finite()
            self.round += 1
            self.local_step = 0
        self._closure = None
        return loss

    def _check_finite(self) -> None:
        """Stop at the first round whose parameters or algorithm state hold NaN/Inf (a diverged robot
        would otherwise poison its neighbours through the mixing)."""
        named = [("parameters", self.flat)] + [(n, getattr(self.algorithm, n)) for n in self.algorithm.state_names]
        for name, t in named:
            if t is not None and not bool(torch.isfinite(t).all()):
                raise FloatingPointError(f"rank {self.rank}, round {self.round}: non-finite values in {name} "
                                         f"({self.algorithm_name}); lower lr, check the data, or resume from "
                                         "an earlier checkpoint")

    @property
    def round_completed(self) -> bool:
        """True right after a step that finished a communication round."""
        return self.local_step == 0 and self.steps > 0

    def stats(self) -> Dict:
        """Counters of this rank: rounds, steps, gradients and the bytes handed to the wire.

        bytes_* include a fixed header of `header_bytes_per_message` bytes per message; payload_bytes_*
        are the flat vectors alone. `monitor` holds evaluation traffic sent through `gather`."""
        out = {"algorithm": self.algorithm_name, "rank": self.rank, "world_size": self.world_size,
               "round": self.round, "local_step": self.local_step, "steps": self.steps,
               "gradient_evaluations": self.gradient_evaluations, "numel": self.numel,
               "dtype": str(self.flat.dtype).replace("torch.", ""),
               "vectors_per_round": self.algorithm.vectors_per_round(),
               "gradients_per_round": self.algorithm.gradients_per_round(),
               "compression": self.compression, "error_feedback": self.error_feedback}
        out.update(self.counter.summary(ALGORITHM))
        last = self.round - 1
        out["bytes_sent_last_round"] = self.counter.bytes_sent_in_round(ALGORITHM, last)
        out["memory_rss_bytes"] = psutil.Process().memory_info().rss
        monitor = self.counter.summary(MONITOR)
        out["monitor"] = {k: monitor[k] for k in ("bytes_sent", "bytes_received", "messages_sent")}
        return out

    def local_traffic(self):
        """Per local robot (one for gloo, N for a simulated team): algorithm bytes sent (headers
        included), payload bytes sent, monitoring bytes sent, and the algorithm bytes uncompressed."""
        return [(c.summary(ALGORITHM)["bytes_sent"], c.summary(ALGORITHM)["payload_bytes_sent"],
                 c.summary(MONITOR)["bytes_sent"], c.summary(ALGORITHM)["uncompressed_bytes_sent"])
                for c in self.counter.robots]

    def gather(self, vector: torch.Tensor, dst: int = 0):
        """Collect `vector` from every rank on `dst` (a list in rank order there, None elsewhere),
        counted as monitoring traffic, not algorithm traffic. A simulated team passes (N, k) rows."""
        return self.network.gather(vector, self.counter, round=self.round, dst=dst, purpose=MONITOR,
                                   channel=self.monitor_channel)

    def state_dict(self) -> dict:
        state = super().state_dict()
        state["decentralized"] = {
            "algorithm": self.algorithm_name, "rank": self.rank, "world_size": self.world_size,
            "numel": self.numel, "stacked": self.stacked, "round": self.round, "local_step": self.local_step,
            "steps": self.steps,
            "gradient_evaluations": self.gradient_evaluations,
            "algorithm_state": self.algorithm.state_dict(),
            "options": {name: getattr(self.algorithm, name) for name in self.algorithm.options},  # informative
            "inner": None if self._inner is None else self._inner.state_dict(),
            "bytes": self.counter.state_dict(),
            "compression": self.codecs.state_dict(),  # a plain codec has no state: only the others
        }
        return state

    def load_state_dict(self, state_dict: dict) -> None:
        state_dict = dict(state_dict)
        extra = state_dict.pop("decentralized", None)
        if extra is None:
            raise ValueError("not a DecentralizedOptimizer state_dict (no 'decentralized' entry)")
        expected = {"algorithm": self.algorithm_name, "rank": self.rank, "world_size": self.world_size,
                    "numel": self.numel, "stacked": self.stacked}
        for key, mine in expected.items():
            if extra.get(key, False) != mine:
                raise ValueError(f"rank {self.rank}: checkpoint was saved with {key}={extra.get(key)!r}, this "
                                 f"optimizer has {key}={mine!r}")
        missing = [k for k in ("round", "local_step", "steps", "gradient_evaluations", "algorithm_state", "inner",
                               "bytes") if k not in extra]
        if missing:
            raise ValueError(f"rank {self.rank}: checkpoint's 'decentralized' entry lacks {missing} (saved by another "
                             "version of cocol_dist, or edited?)")
        saved = extra.get("compression", {"settings": self.codecs.settings, "codecs": {}})
        self.codecs.check_settings(saved, self.rank)  # before anything is loaded
        super().load_state_dict(state_dict)
        for k in ("round", "local_step", "steps", "gradient_evaluations"):
            setattr(self, k, extra[k])
        self.algorithm.load_state_dict({k: self._as_rows(v) for k, v in extra["algorithm_state"].items()})
        if self._inner is not None and extra["inner"] is not None:
            inner = extra["inner"]
            self._inner.load_state_dict({**inner, "state": {
                key: {name: self._as_rows(v) for name, v in entry.items()} for key, entry in inner["state"].items()}})
        self.counter.load_state_dict(extra["bytes"])
        self.codecs.load_state_dict(saved, self.rank)

    def _as_rows(self, value):
        """A saved per-robot tensor of a one-robot checkpoint from before the team model, (d,) -> (1, d)."""
        if torch.is_tensor(value) and value.dim() == 1 and self.robots == 1:
            return value.reshape(1, -1)
        return value

    def __repr__(self) -> str:
        return (f"DecentralizedOptimizer(algorithm={self.algorithm_name!r}, rank={self.rank}/{self.world_size}, "
                f"numel={self.numel}, inner={self.inner_name!r}, round={self.round})")


__all__ = ["DecentralizedOptimizer", "INNER_OPTIMIZERS", "HEADER_BYTES", "suggested_consensus_step"]
