"""The training runner, one module per job (docs/design.md#the-runner):

    task.py        what an example supplies: `Task` (flags, defaults, data, model) and `Robot`
    flags.py       the run's command line: parser, the flag declaration, `check_flags`, `optimizer_config`
    optimizers.py  the run's optimizer: `CentralizedOptimizer`, `build_optimizer`, graphs, the lr decay
    backends.py    gloo or simulated: joining the team, agreeing across ranks, saving models
    records.py     the run directory: config and JSONL log, checkpoints, progress, the final line
    metrics.py     one evaluation's log row: metrics and traffic of every robot, consensus error
    session.py     one run: setup, the training loop, resume; `run` and `main`

`cocol_dist.runner` re-exports the names examples and tests use.
"""
