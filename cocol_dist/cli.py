"""`cocol-dist` command line (also `python -m cocol_dist`).

    cocol-dist run --robots 5 examples/quadratic.py --algorithm cocol
    cocol-dist algorithms
    cocol-dist topology random 10 --fiedler 1.0
    cocol-dist info
    cocol-dist report runs/cocol runs/dsgd --out report/
    cocol-dist floorplan --out plan/ --scenario high          # a plan, paths and a picture for mapping
    cocol-dist maps runs/mapping-cocol runs/mapping-dinno --out maps.png
"""
from __future__ import annotations

import platform
import shlex
import sys

import click

from . import launcher
from .topology import TOPOLOGIES

_RUN_HELP = """Start ROBOTS robot processes running SCRIPT (with ARGS) on this machine, via torchrun.

Everything after SCRIPT goes to the script, e.g.

    cocol-dist run --robots 5 examples/quadratic.py --algorithm cocol

On one machine with no --master-port, torchrun's --standalone rendezvous picks a free port. Across
machines, run the same command on each with --nnodes, its own --node-rank and the --master-addr and
--master-port of machine 0 (the team then has nnodes x robots robots). Exits with torchrun's exit code.
"""


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cocol_dist", prog_name="cocol-dist")
def main():
    """Decentralized learning for robot teams: one robot = one process in a torch.distributed group."""


@main.command(help=_RUN_HELP, context_settings={"ignore_unknown_options": True, "allow_interspersed_args": False})
@click.option("--robots", "-n", type=int, required=True, help="Robot processes on this machine.")
@click.option("--nnodes", type=int, default=1, show_default=True, help="Machines taking part.")
@click.option("--node-rank", type=int, default=0, show_default=True, help="This machine's index, 0..nnodes-1.")
@click.option("--master-addr", default="127.0.0.1", show_default=True, help="Address of machine 0.")
@click.option("--master-port", type=int, default=None,
              help="Port on machine 0 [default: a free port on one machine, 29500 across machines].")
@click.option("--rdzv", metavar="HOST:PORT", default=None,
              help="Use torchrun's c10d rendezvous at HOST:PORT instead of --master-addr/--master-port.")
@click.option("--max-restarts", type=int, default=0, show_default=True,
              help="Times torchrun restarts the whole team after a robot fails.")
@click.option("--ifname", default=None, help="Network interface for gloo (sets GLOO_SOCKET_IFNAME), e.g. eth0.")
@click.option("--dry-run", is_flag=True, help="Print the torchrun command instead of running it.")
@click.argument("script")
@click.argument("script_args", nargs=-1, type=click.UNPROCESSED)
@click.pass_context
def run(ctx, robots, nnodes, node_rank, master_addr, master_port, rdzv, max_restarts, ifname, dry_run, script,
        script_args):
    kwargs = dict(robots=robots, nnodes=nnodes, node_rank=node_rank, master_addr=master_addr,
                  master_port=master_port, rdzv=rdzv, max_restarts=max_restarts, ifname=ifname)
    try:
        if dry_run:
            cmd = launcher.torchrun_command(script, script_args, **kwargs)
            env = [f"GLOO_SOCKET_IFNAME={shlex.quote(ifname)}"] if ifname else []
            click.echo(" ".join(env + [shlex.quote(c) for c in cmd]))
            return
        rc = launcher.launch(script, script_args, **kwargs)
    except ValueError as e:
        raise click.UsageError(str(e), ctx) from None
    ctx.exit(rc)


def _summary(cls) -> str:
    """First line of the algorithm's docstring, else of its module's."""
    doc = cls.__doc__ or sys.modules[cls.__module__].__doc__ or ""
    lines = doc.strip().splitlines()
    return lines[0].strip() if lines else ""


def _table(rows, headers) -> str:
    rows = [headers] + rows
    widths = [max(len(r[i]) for r in rows) for i in range(len(headers) - 1)]
    out = []
    for row in rows:
        out.append("  ".join([c.ljust(w) for c, w in zip(row, widths)] + [row[-1]]).rstrip())
    return "\n".join(out)


@main.command()
@click.option("--verbose", "-v", is_flag=True, help="Also explain each hyperparameter.")
def algorithms(verbose):
    """List the algorithms with their default hyperparameters (all also take lr)."""
    from . import ALGORITHMS

    rows = []
    for name, cls in ALGORITHMS.items():
        hps = ", ".join(f"{k}={h.default!r}" for k, h in cls.hyperparameters.items()) or "-"
        rows.append([name, cls.default_inner or "-", hps, _summary(cls)])
    click.echo(_table(rows, ["algorithm", "inner", "hyperparameters (defaults)", "description"]))
    if verbose:
        for name, cls in ALGORITHMS.items():
            if cls.hyperparameters:
                click.echo(f"\n{name}:")
                for k, h in cls.hyperparameters.items():
                    req = f" ({h.requirement})" if h.requirement else ""
                    click.echo(f"  {k} = {h.default!r}: {h.doc}{req}")


def _range(values, fmt="{:.6g}") -> str:
    if not values:
        return "-"
    lo, hi = min(values), max(values)
    return fmt.format(lo) if lo == hi else f"{fmt.format(lo)} .. {fmt.format(hi)}"


@main.command(help="Describe a KIND topology over N robots: edges, degrees, connectivity, mixing weights (of "
                   "round 0 for a time-varying one). KIND: "
                   + "; ".join(f"{name}: {text}" for name, text in TOPOLOGIES.items()) + ".")
@click.argument("kind", type=click.Choice(list(TOPOLOGIES)))
@click.argument("n", type=int)
@click.option("--fiedler", type=float, default=1.0, show_default=True,
              help="random: target algebraic connectivity.")
@click.option("--tol", type=float, default=0.01, show_default=True, help="random: allowed deviation from --fiedler.")
@click.option("--seed", type=int, default=0, show_default=True, help="random, random-varying: seed of the graphs.")
def topology(kind, n, fiedler, tol, seed):
    from . import topology as topo

    try:
        if kind == "random":  # the named graph with this command's own connectivity window
            graph = topo.random_geometric(n, fiedler=fiedler, tol=tol, seed=seed)
        else:
            graph = topo.as_schedule(topo.from_name(kind, n, seed))(0)
        lam2 = topo.algebraic_connectivity(graph)
        W = topo.metropolis_weights(graph)
    except topo.TopologyError as e:
        raise click.ClickException(str(e)) from None

    degrees = [d for _, d in graph.degree()]
    edge_w = [float(W[u, v]) for u, v in graph.edges()]
    self_w = [float(W[i, i]) for i in range(n)]
    title = f"{kind}, {n} robot{'s' if n != 1 else ''}" + (", round 0" if kind == "random-varying" else "")
    if kind == "random":
        title += f" (fiedler {fiedler} ± {tol}, seed {seed}, radius {graph.graph['radius']:.4g})"
    connected = "connected" if n == 1 or lam2 > 0 else "disconnected"
    click.echo(title)
    click.echo(f"  nodes                        {graph.number_of_nodes()}")
    click.echo(f"  edges                        {graph.number_of_edges()}")
    click.echo(f"  degree                       {_range(degrees, '{:d}')}")
    click.echo(f"  algebraic connectivity (λ₂)  {lam2:.6f} ({connected})")
    click.echo(f"  Metropolis weight, edge      {_range(edge_w)}")
    click.echo(f"  Metropolis weight, self      {_range(self_w)}")


@main.command()
def info():
    """Versions and whether gloo (the CPU/TCP backend) is available."""
    import networkx
    import numpy
    import torch
    import torch.distributed as dist

    from . import __version__

    gloo = dist.is_available() and dist.is_gloo_available()
    for name, value in [("cocol_dist", __version__), ("torch", torch.__version__),
                        ("networkx", networkx.__version__), ("numpy", numpy.__version__),
                        ("python", platform.python_version()),
                        ("gloo", "available" if gloo else "NOT available (cocol_dist needs it)")]:
        click.echo(f"{name:<11} {value}")


def _parse_thresholds(ctx, param, value):
    if value is None:
        return None
    try:
        return [float(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, e.g. 0.9,0.93,0.95; got {value!r}") from None


@main.command()
@click.argument("run_dirs", nargs=-1, required=True, metavar="RUN_DIR...")
@click.option("--out", "-o", "out_dir", required=True, help="Directory for the plots and tables (created).")
@click.option("--metric", "-m", "metrics", multiple=True,
              help="Metric to plot (repeatable); the first one gets the threshold table [default: all logged].")
@click.option("--thresholds", callback=_parse_thresholds, metavar="T1,T2,...",
              help="Thresholds of the first metric [default: 0.9,0.93,0.95 for accuracy, else quartiles].")
@click.option("--higher-is-better/--lower-is-better", default=None,
              help="Direction of the first metric [default: lower for names with loss/mse/error].")
@click.option("--band", type=click.Choice(["auto", "seeds", "robots"]), default="auto", show_default=True,
              help="Band drawn around each line: min..max over seeds (runs differing only by seed become one "
                   "line and one table row), over robots (every run on its own), or auto: seeds for groups of "
                   "several runs, robots for single runs.")
def report(run_dirs, out_dir, metrics, thresholds, higher_is_better, band):
    """Plot metrics vs rounds, bandwidth (and env steps) for RUN_DIRs and tabulate rounds/MB to reach thresholds."""
    import warnings

    from . import report as rep

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", rep.ReportWarning)
        try:
            written = rep.report(run_dirs, out_dir, metrics=list(metrics) or None, thresholds=thresholds,
                                 higher_is_better=higher_is_better, band=band)
        except rep.ReportError as e:
            raise click.ClickException(str(e)) from None
    for w in caught:
        click.echo(f"Warning: {w.message}", err=True)
    click.echo(written["thresholds"].read_text(encoding="utf-8"))
    click.echo("Wrote:")
    for path in written.values():
        click.echo(f"  {path}")


@main.command()
@click.option("--out", "-o", "out_dir", required=True, help="Directory for floorplan.png, trajectories/, world.png.")
@click.option("--floorplan", default=None, help="Use this occupancy PNG instead of generating one.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the generated plan and paths.")
@click.option("--size", type=int, nargs=2, default=(400, 540), show_default=True, metavar="ROWS COLS",
              help="Size of a generated plan in pixels.")
@click.option("--robots", "-n", type=int, default=7, show_default=True, help="Paths to generate.")
@click.option("--scenario", type=click.Choice(["low", "high"]), default="low", show_default=True,
              help="low heterogeneity (shared routes) or high (each robot its own rooms).")
@click.option("--scans-per-robot", type=int, default=2430, show_default=True, help="About this many poses per path.")
def floorplan(out_dir, floorplan, seed, size, robots, scenario, scans_per_robot):
    """Write a floor plan and robot paths for examples/mapping.py (--floorplan/--trajectories), and a picture."""
    import os

    from .data import floorplan as fp, trajectories as tr
    from .tasks.mapping import draw_world

    try:
        plan = fp.FloorPlan(fp.load_floorplan(floorplan)) if floorplan else fp.generate_floorplan(seed=seed,
                                                                                                   size=tuple(size))
        paths = tr.generate_trajectories(plan, robots=robots, scenario=scenario, seed=seed,
                                         scans_per_robot=scans_per_robot)
        os.makedirs(out_dir, exist_ok=True)
        fp.save_floorplan(plan.occupancy, os.path.join(out_dir, "floorplan.png"))
        tr.save_waypoints(paths, os.path.join(out_dir, "trajectories"))
        picture = draw_world(out_dir, os.path.join(out_dir, "world.png"))
    except (ValueError, OSError) as e:
        raise click.ClickException(str(e)) from None
    overlap = tr.path_overlap([tr.interpolate(fp.normalized_to_world(w, plan.shape)) for w in paths], plan.shape)
    click.echo(f"plan {plan.shape[0]}x{plan.shape[1]} px, free {plan.free_fraction:.0%}; {robots} paths "
               f"({scenario} heterogeneity, mean overlap {overlap.mean():.2f})")
    click.echo(f"Wrote:\n  {os.path.join(out_dir, 'floorplan.png')}\n  {os.path.join(out_dir, 'trajectories')}/"
               f"1..{robots}.npy\n  {picture}")
    click.echo(f"Train on it: torchrun --nproc_per_node {robots} examples/mapping.py --floorplan "
               f"{os.path.join(out_dir, 'floorplan.png')} --trajectories {os.path.join(out_dir, 'trajectories')}")


@main.command()
@click.argument("run_dirs", nargs=-1, required=True, metavar="RUN_DIR...")
@click.option("--out", "-o", "out_png", required=True, help="PNG to write.")
@click.option("--robot", type=int, default=0, show_default=True, help="Whose model to draw in each run.")
def maps(run_dirs, out_png, robot):
    """Draw the ground truth beside one robot's reconstructed map in each mapping run, with its SSIM."""
    from .tasks.mapping import draw_maps
    try:
        click.echo(draw_maps(list(run_dirs), out_png, robot=robot))
    except (FileNotFoundError, ValueError, OSError) as e:
        raise click.ClickException(str(e)) from None


if __name__ == "__main__":  # pragma: no cover
    main(prog_name="cocol-dist")
