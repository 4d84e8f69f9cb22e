"""Neural implicit mapping (paper §V-B, experiment-spec §4): robots drive closed loops through a
building, scan it with a 2D lidar and learn one occupancy field f(x, y) → (0, 1) together, talking
only to the robots within radio range.

What each robot sees, round by round:
- Its path is interpolated from waypoints and one lidar scan (20 beams × 25 points, labels {0, 1})
  is taken at every interpolated pose, once, at start-up, and cached on disk (--scan-cache, keyed by the
  plan, the poses and the lidar settings), so later runs on the same plan and paths skip the lidar.
- A --floorplan image gets the paper's border (--border; 30 px on its 2167 px plan, scaled).
- Motion is tied to rounds: at round k the robot stands at pose p(k) = (W − 1 + k·s) mod M (s =
  --scans-per-round, M poses on its loop) and trains only on the latest W scans (--window), a sliding
  window along its path. Every algorithm therefore sees the same data at the same round, however many
  batches it draws per round (the paper's code moved robots per batch consumed, so DiNNO and K-GT,
  with 5 batches a round, travelled 2.5 times as fast as CoCoL with 2 and 5 times as fast as DSGT;
  experiment-spec §4.4).
- The graph of round k is the disk graph of the robots' positions at p(k) with radius --comm-radius
  (a fraction of the map diagonal); every rank computes all robots' positions from the same files,
  so all ranks agree on it without talking (the message header's graph hash checks that they do).
  Rounds with a disconnected graph are allowed and counted in the log (`disconnected_rounds`).

Speed: on a CPU a round is the robots' forward/backward passes (compute-bound: --sim-batching vmap is
slower than the default loop at the paper's 12,500-point batches, docs/results/mapping.md); evaluation
takes every robot's model through the grid and the validation scans chunk by chunk (batched over the
robots with vmap under --sim-batching vmap). `--device cuda` (with
--backend sim, and --sim-batching vmap) runs the whole team on a GPU.

Metrics per robot: ssim and mse of its predicted occupancy grid against the ground truth (the
paper's metric.py: the map at every `stride`-th pixel, skimage SSIM with the ground truth's data
range), and val_loss: the mean BCE on scans from random free-space poses. The paper logs 25 × that
mean (a sum over 25 batch means); divide its numbers by 25 to compare.
"""
from .model import EVAL_CHUNK, FourierNet, Sine, evaluate_models, map_metrics, predict_grid
from .pictures import draw_maps, draw_world, load_run_world, robot_map
from .task import CENTRALIZED_ROBOTS, MappingTask
from .world import (MESH_COLUMNS, PAPER_COMM_RADIUS, PAPER_LONG_SIDE, SCAN_CACHE_VERSION, DiskSchedule, Paths,
                    Positions, Route, ScanStream, World, cached_scans, default_scan_cache, lidar_settings)

__all__ = ["CENTRALIZED_ROBOTS", "DiskSchedule", "EVAL_CHUNK", "FourierNet", "MESH_COLUMNS", "MappingTask",
           "PAPER_COMM_RADIUS", "PAPER_LONG_SIDE", "Paths", "Positions", "Route", "SCAN_CACHE_VERSION", "ScanStream",
           "Sine", "World", "cached_scans", "default_scan_cache", "draw_maps", "draw_world", "evaluate_models",
           "lidar_settings", "load_run_world", "map_metrics", "predict_grid", "robot_map"]
