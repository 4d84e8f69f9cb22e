"""MNIST collaborative classification (paper §V-A, experiment-spec §3): N robots, each with its own
digits, learn one classifier. Offline the 10k test set is split into train/validation (see `load`)."""
from __future__ import annotations

import os

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..data import mnist as data
from .. import runtime
from ..errors import UsageError
from ..training.task import CENTRALIZED, Robot, Task
from ..team import StackedModel

BATCH_SIZE = 64
EVAL_BATCH = 1000
SHARED_OFFLINE_COPY = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "mnist")


def resolve_dataset(cfg, rank):
    """--data-dir: that directory only. Otherwise the cache (`$COCOL_DIST_DATA` or ~/.cache/cocol_dist/mnist):
    rank 0 downloads missing files (checksums verified) while the others wait; if that fails (offline) the
    10k test-set copy in ../shared/data/mnist beside the checkout is used, and the run's log says so."""
    seed = cfg["seed"]
    try:
        if cfg["data_dir"]:
            return data.load(cfg["data_dir"], seed=seed), None
        cache, note = data.default_cache_dir(), None
        if not cfg["no_download"]:
            failed = None
            if rank == 0:
                try:
                    data.download(cache)
                except data.MNISTError as exc:
                    if cfg["download"]:
                        failed = exc
                    note = f"download failed: {str(exc).split(': http')[0]}"
            runtime.barrier()  # reached by rank 0 also when its download failed: nobody waits for it in vain
            if failed is not None:
                raise failed
        try:
            return data.load(cache, seed=seed), note
        except data.MNISTError:
            if cfg["download"] or not os.path.isdir(SHARED_OFFLINE_COPY):
                raise
            return data.load(os.path.normpath(SHARED_OFFLINE_COPY), seed=seed), note
    except data.MNISTError as exc:
        raise UsageError(str(exc)) from None


class MNISTConvNet(nn.Module):
    """The paper's CNN: conv 1→3 (5×5), ReLU, max-pool 2, 432→64, ReLU, 64→10, log-softmax (28,440 params)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(1, 3, kernel_size=5)
        self.fc1 = nn.Linear(3 * 12 * 12, 64)
        self.fc2 = nn.Linear(64, 10)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.conv(x)), 2).flatten(1)
        return F.log_softmax(self.fc2(F.relu(self.fc1(x))), dim=1)


class Batches:
    """Endless full minibatches of one robot's shard: a fresh seeded permutation every epoch, a batch
    that crosses an epoch boundary continues into the next one (so every batch has the same size and
    a simulated team can stack them)."""

    def __init__(self, images: torch.Tensor, labels: torch.Tensor, batch_size: int, seed: int):
        self.images, self.labels, self.batch_size = images, labels, batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.order, self.position, self.epoch = torch.empty(0, dtype=torch.long), 0, 0

    def _indices(self, k: int) -> torch.Tensor:
        parts = []
        while k > 0:
            if self.position >= len(self.order):
                self.order, self.position = torch.randperm(len(self.labels), generator=self.generator), 0
                self.epoch += 1
            take = self.order[self.position:self.position + k]
            self.position += len(take)
            k -= len(take)
            parts.append(take)
        return torch.cat(parts)

    def next(self):
        idx = self._indices(self.batch_size)
        return self.images[idx], self.labels[idx]

    def state(self) -> dict:
        return {"generator": self.generator.get_state(), "order": self.order.clone(), "position": self.position,
                "epoch": self.epoch}

    def load_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])
        self.order, self.position, self.epoch = state["order"].clone(), state["position"], state["epoch"]


class MNISTTask(Task):
    """Collaborative MNIST classification: one digit class per robot on a ring (the paper's Fig. 2).
    Robots: torchrun --nproc_per_node 10 examples/mnist.py; centralized: python examples/mnist.py
    --algorithm centralized."""
    name = "mnist"
    metrics = ("accuracy", "loss")
    default_rounds = 2000
    default_eval_every = 20

    def add_arguments(self, g):
        g.add_argument("--split", default="one-class", choices=sorted(data.SPLITS),
                       help="one-class: robot i holds digit class(es) i (N | 10); two-classes: labels sorted, "
                            "equal contiguous chunks (≤ 2 classes per robot); iid: random equal shards")
        g.add_argument("--batch-size", type=int, default=BATCH_SIZE, help="training minibatch per robot")
        g.add_argument("--centralized-batch", type=int, default=10 * BATCH_SIZE,
                       help="centralized: minibatch of one step (one step per round; default = 10 robots' batches)")
        g.add_argument("--download", action="store_true",
                       help="require the full MNIST: download it into the cache if missing, fail if that fails")
        g.add_argument("--no-download", action="store_true",
                       help="never try to download (default: try once, then fall back to an offline copy)")
        g.add_argument("--train-subset", type=int, default=None,
                       help="use only this many training images per robot (quick tests)")
        g.add_argument("--val-subset", type=int, default=None, help="use only this many validation images")

    def check(self, args, n):
        if min(args.batch_size, args.centralized_batch) < 1 or any(
                v is not None and v < 1 for v in (args.train_subset, args.val_subset)):
            raise UsageError("--batch-size, --centralized-batch, --train-subset and --val-subset must be >= 1")
        if args.download and args.no_download:
            raise UsageError("--download (require the full MNIST) and --no-download contradict each other; "
                             "pass one of them")
        if args.algorithm == CENTRALIZED:
            return []
        if args.split == "one-class":
            try:  # needs only N, not the data: refused before any robot loads anything
                data.split_one_class(np.arange(data.NUM_CLASSES), n)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
        if n == 1:
            return [f"warning: with --split {args.split} this one robot holds every training image, all ten "
                    "digits" + (" (not one digit class)" if args.split == "one-class" else "")]
        return []

    def algorithm_defaults(self, algorithm):
        # experiment-spec §3.4: batch 64, 2000 rounds, Adam with log decay 5e-3 → 5e-4 for CoCoL/DiNNO.
        return {
            "cocol": {"lr": 5e-3, "lr_final": 5e-4, "local_steps": 2, "mu": 0.1, "inner": "adam"},
            "dinno": {"lr": 5e-3, "lr_final": 5e-4, "local_steps": 2, "rho": 0.5, "rho_scaling": 1.0003,
                      "inner": "adam"},
            "dsgt": {"lr": 5e-3},
            "kgt": {"lr": 5e-3, "local_steps": 5, "outer_lr": 1.0},
            "dsgd": {"lr": 5e-3, "inner": "sgd"},
            "allreduce": {"lr": 5e-3, "lr_final": 5e-4, "inner": "adam"},
            CENTRALIZED: {"lr": 5e-3, "lr_final": 5e-4, "inner": "adam"},
        }[algorithm]

    def _data(self, cfg, rank, n):
        """Validation tensors and a per-robot (shard images, labels) builder."""
        ds, note = resolve_dataset(cfg, rank)
        labels = ds.train_labels.numpy()
        if cfg["algorithm"] == CENTRALIZED:
            shards = [np.arange(len(labels))]
        else:
            try:
                shards = data.make_split(cfg["split"], labels, n, seed=cfg["seed"])
            except ValueError as exc:
                raise UsageError(str(exc)) from None
        val_images, val_labels = data.normalize(ds.val_images), ds.val_labels
        if cfg["val_subset"]:
            val_images, val_labels = val_images[:cfg["val_subset"]], val_labels[:cfg["val_subset"]]
        batch = cfg["centralized_batch"] if cfg["algorithm"] == CENTRALIZED else cfg["batch_size"]

        def shard(i):
            idx = shards[i]
            if cfg["train_subset"]:
                idx = np.random.default_rng(cfg["seed"] + i).permutation(idx)[:cfg["train_subset"]]
            images, targets = data.normalize(ds.train_images[idx]), ds.train_labels[idx]
            return Batches(images, targets, batch, seed=cfg["seed"] * 1000 + i + 1), sorted(set(targets.tolist()))

        describe = {"source": ds.source + (f" [{note}]" if note else ""), "data_dir": str(ds.data_dir),
                    "full": ds.full, "split": cfg["split"], "validation_images": int(len(val_labels)),
                    "batch_size": batch}
        return val_images, val_labels, shard, describe

    def robot(self, cfg, rank, n):
        val_images, val_labels, shard, describe = self._data(cfg, rank, n)
        batches, classes = shard(rank)
        model = MNISTConvNet()

        def next_loss():
            x, y = batches.next()
            return F.nll_loss(model(x), y)

        def evaluate():
            correct, nll = 0, 0.0
            for i in range(0, len(val_labels), EVAL_BATCH):
                out = model(val_images[i:i + EVAL_BATCH])
                y = val_labels[i:i + EVAL_BATCH]
                nll += float(F.nll_loss(out, y, reduction="sum"))
                correct += int((out.argmax(1) == y).sum())
            return {"accuracy": correct / len(val_labels), "loss": nll / len(val_labels)}

        describe.update(train_images_this_robot=int(len(batches.labels)), classes_this_robot=classes)
        return Robot(model=model, next_loss=next_loss, evaluate=evaluate, describe=describe,
                     state=batches.state, load_state=batches.load_state)

    def team(self, cfg, n, vectorize=False):
        """All n robots in one process (simulated network): stacked model, stacked batches."""
        val_images, val_labels, shard, describe = self._data(cfg, 0, n)
        robots = [shard(i) for i in range(n)]
        model = StackedModel(MNISTConvNet(), n, vectorize=vectorize)

        def next_loss():
            xs, ys = zip(*(b.next() for b, _ in robots))
            out = model(torch.stack(xs))  # (robots, batch, 10)
            # robot i's parameters only see robot i's loss (computed exactly as its gloo process would)
            return sum(F.nll_loss(out[i], y) for i, y in enumerate(ys))

        def evaluate():
            correct, nll = torch.zeros(n), torch.zeros(n, dtype=torch.float64)
            chunk = max(1, EVAL_BATCH * 10 // n)  # bound the stacked activations' memory
            for i in range(0, len(val_labels), chunk):
                out = model(val_images[i:i + chunk], shared_input=True)  # (robots, chunk, 10)
                y = val_labels[i:i + chunk].expand(n, -1)
                nll += F.nll_loss(out.flatten(0, 1), y.flatten(), reduction="none").view(y.shape).sum(1).double()
                correct += (out.argmax(2) == y).sum(1)
            return [{"accuracy": float(c) / len(val_labels), "loss": float(s) / len(val_labels)}
                    for c, s in zip(correct, nll)]

        describe.update(train_images_per_robot=[int(len(b.labels)) for b, _ in robots],
                        classes_per_robot=[c for _, c in robots])
        return Robot(model=model, next_loss=next_loss, evaluate=evaluate, describe=describe,
                     save=lambda i: model.robot_state_dict(i),
                     state=lambda: [b.state() for b, _ in robots],
                     load_state=lambda states: [b.load_state(s) for (b, _), s in zip(robots, states)])
