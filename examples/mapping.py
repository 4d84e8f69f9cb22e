"""Neural implicit mapping: seven robots scan a building with a 2D lidar while driving their loops and
learn one occupancy map, talking only to robots within radio range (the paper's §V-B).

    torchrun --nproc_per_node 7 examples/mapping.py --algorithm cocol                 # generated plan and paths
    torchrun --nproc_per_node 7 examples/mapping.py --floorplan PLAN.png --trajectories DIR --algorithm dinno
    python examples/mapping.py --algorithm centralized                                # one model, pooled scans
    python examples/mapping.py --backend sim --robots 7 --algorithm cocol             # all robots in one process
    # the paper's building and paths, at its scale, on a GPU (all robots in one process)
    python examples/mapping.py --backend sim --robots 7 \
        --floorplan ../shared/data/floorplans/cubicasa-32/floor_img.png \
        --trajectories ../shared/data/floorplans/cubicasa-32/tight_paths --batch-size 12500 --val-scans 500 \
        --rounds 4000 --eval-every 20 --device cuda --sim-batching vmap
    cocol-dist floorplan --floorplan PLAN.png --scenario high --out plan/            # paths for your own building
    python examples/mapping.py --help

A --floorplan image gets the paper's border (30 px on its 2167 px plan, scaled; --border); the robots'
lidar scans are computed once per plan, path and lidar settings and cached in ~/.cache/cocol_dist/scans
(--scan-cache DIR, or none).

Writes the run directory (config.json, log.jsonl, models/, floorplan.png, trajectories/);
`cocol-dist report RUN...` plots runs and `cocol-dist maps RUN...` draws the robots' maps.
"""
from cocol_dist.runner import main
from cocol_dist.tasks.mapping import MappingTask

if __name__ == "__main__":
    main(MappingTask())
