"""One evaluation's figures, gathered on rank 0: every robot's metrics and traffic, and how far the
robots' models are from agreeing.

consensus_error = sqrt(mean_i ‖θᵢ − θ̄‖²) / ‖θ̄‖: the robots' RMS distance to their average, relative to
the average's norm (0 when every robot holds the same model).
"""
from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch


def gather_evaluation(metrics, names: tuple, opt, compute_seconds: float = 0.0,
                      with_consensus: bool = True) -> Optional[dict]:
    """The log row's team-wide figures on rank 0 (None on the other ranks), from this process's
    `metrics` (a dict, or a simulated team's list of one dict per robot), its robots' `compute_seconds`
    (each) and the optimizer's traffic and communication time.

    Keys: bytes, payload_bytes, monitor_bytes, uncompressed_bytes (summed over all robots),
    compression_ratio, compute_seconds and communication_seconds (team means), consensus_error (unless
    `with_consensus` is False: it gathers every model), and from `summarize` robots{metric: [...]} and
    <metric>_mean/_min/_max. Gathering is monitoring traffic (counted in monitor_bytes from the next row on)."""
    local_rows = metrics if isinstance(metrics, list) else [metrics]
    seconds = [compute_seconds, opt.stats()["communication_seconds"] / len(local_rows)]
    local = torch.tensor([[row[m] for m in names] + seconds + list(t)
                          for row, t in zip(local_rows, opt.local_traffic())], dtype=torch.float64)
    # the optimizer's shape of a message: (robots, k) for a simulated team, (k,) for one robot
    gathered = opt.gather(local.reshape(*opt.flat.shape[:-1], -1))
    vectors = opt.gather(opt.flat.detach()) if with_consensus else None
    if gathered is None:
        return None
    k = len(names)
    rows = [dict(zip(names, g[:k].tolist())) for g in gathered]
    traffic = [tuple(int(x) for x in g[k + 2:].tolist()) for g in gathered]
    sent, raw = sum(t[0] for t in traffic), sum(t[3] for t in traffic)
    out = {"bytes": sent, "payload_bytes": sum(t[1] for t in traffic), "monitor_bytes": sum(t[2] for t in traffic),
           "uncompressed_bytes": raw, "compression_ratio": raw / sent if sent else 1.0,
           "compute_seconds": sum(float(g[k]) for g in gathered) / len(gathered),
           "communication_seconds": sum(float(g[k + 1]) for g in gathered) / len(gathered)}
    if vectors is not None:
        out["consensus_error"] = consensus_error(vectors)
    return {**out, **summarize(rows)}


def summarize(metrics: List[Dict[str, float]]) -> dict:
    """robots{metric: [per robot]} and each metric's mean, min and max over the robots."""
    per_robot = {m: [float(r[m]) for r in metrics] for m in metrics[0]}
    row: Dict[str, object] = {"robots": per_robot}
    for m, values in per_robot.items():
        row[f"{m}_mean"] = float(np.mean(values))
        row[f"{m}_min"] = float(np.min(values))
        row[f"{m}_max"] = float(np.max(values))
    return row


def consensus_error(vectors: List[torch.Tensor]) -> float:
    stack = torch.stack([v.double() for v in vectors])
    mean = stack.mean(0)
    rms = (stack - mean).pow(2).sum(1).mean().sqrt()
    return float(rms / mean.norm().clamp_min(1e-30))
