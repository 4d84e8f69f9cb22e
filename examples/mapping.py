"""Neural implicit mapping: seven robots scan a building with a 2D lidar while driving their loops and
learn one occupancy map, talking only to robots within radio range (the paper's §V-B).

    torchrun --nproc_per_node 7 examples/mapping.py --algorithm cocol                 # generated plan and paths
    torchrun --nproc_per_node 7 examples/mapping.py --floorplan PLAN.png --trajectories DIR --algorithm dinno
    python examples/mapping.py --algorithm centralized                                # one model, pooled scans
    python examples/mapping.py --backend sim --robots 7 --algorithm cocol             # all robots in one process
    python examples/mapping.py --help

Writes the run directory (config.json, log.jsonl, models/, floorplan.png, trajectories/);
`cocol-dist report RUN...` plots runs and `cocol-dist maps RUN...` draws the robots' maps.
"""
from cocol_dist.runner import run
from cocol_dist.tasks.mapping import MappingTask

if __name__ == "__main__":
    run(MappingTask())
