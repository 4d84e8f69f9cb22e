"""Weak radio links: time to accuracy over a rate-limited link, measured on shaped veth and simulated.

    sudo python benchmarks/weak_links.py                                   # every phase (resumable)
    sudo python benchmarks/weak_links.py --phase veth --rates 1mbit --seeds 0
    python benchmarks/weak_links.py --phase validate                       # needs the veth runs
    python benchmarks/weak_links.py --phase teams --teams 10 20 50 100
    python benchmarks/weak_links.py --report-only                          # rewrite the page

Phases (each run is skipped when its results exist with the same settings; results live under
docs/results/weak_links/, so the page can be rebuilt from a clean checkout):

- **veth**: MNIST on 4 robots across two emulated hosts (network namespaces joined by a veth pair,
  benchmarks/wire_bytes.py), ranks 0,1 on host A and 2,3 on host B on ring(4), so the edges 1-2 and 3-0
  cross the link. Both ends of the veth are rate-limited with tc's token bucket (`tbf`); delay and loss
  would need `netem`, which is used only where the kernel has it (detected; the page says which runs had
  it). Each run stops at --target mean accuracy, at --rounds, or at --time-limit seconds.
- **validate**: paired short runs (--validate-rounds rounds, evaluated at the start and the end only) of
  the same 4 robots over the unshaped veth and over each shaped rate; then the simulated network with
  the unshaped round as --compute-time and a link file of the veth (the crossing edges of each direction
  share one transmitter at the shaped rate; edges inside a host are unlimited): simulated vs measured
  seconds per round.
- **teams**: Table I-sized teams (N robots, the scaling benchmark's random graph and two-classes split)
  on the simulated network, each run priced on every --team-rates link at once, to --target.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from typing import List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import wire_bytes  # noqa: E402
from jobs import finished, mark_done, portable  # noqa: E402

RESULTS = os.path.join(ROOT, "docs", "results", "weak_links")
PAGE = os.path.join(ROOT, "docs", "results", "weak_links.md")
DATA = os.path.join("..", "shared", "data", "mnist")  # relative to the checkout, where every run starts
THRESHOLDS = (0.90, 0.93)
# settings = algorithm:compression; the compressors are the best of docs/results/compression.md
SETTINGS = ("cocol:none", "cocol:sign", "cocol:qsgd:4", "dinno:none", "dinno:qsgd:8", "dinno:sign")
# Ethernet + IPv4 + TCP (timestamps) headers per full 1448-byte segment: what tbf counts beyond our bytes
TCP_FRAMING = 66 / 1448
# the opposite direction's ACKs share each direction of the link: one 66-byte ACK per two full segments
# (delayed ACKs); the exchanges are symmetric, so they cost each direction this share of its own bytes
TCP_ACKS = 66 / (2 * 1448)
LINK_OVERHEAD = TCP_FRAMING + TCP_ACKS
HOST_OF = (0, 0, 1, 1)  # ranks 0,1 on host A, 2,3 on host B
TC_LATENCY = "2s"       # tbf queue length in time: large, so the shaper delays packets instead of dropping them


# -- traffic control on the emulated hosts ---------------------------------------------------------------
def _tc(host: wire_bytes.Host, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "netns", "exec", host.ns, "tc", *args], capture_output=True, text=True,
                          check=check, timeout=30)


def shape(host: wire_bytes.Host, rate: str) -> str:
    """Rate-limit what `host` sends over its veth end with a token bucket; returns the qdisc as tc shows it.
    The bucket holds 20 ms of traffic (at least 16 KiB, so a full-size frame always fits)."""
    from cocol_dist.links import parse_rate
    burst = max(16 * 1024, int(parse_rate(rate) / 8 * 0.02))
    _tc(host, "qdisc", "replace", "dev", host.ifname, "root", "tbf", "rate", rate, "burst", str(burst),
        "latency", TC_LATENCY)
    return _tc(host, "qdisc", "show", "dev", host.ifname).stdout.strip()


def netem_available(host: wire_bytes.Host) -> bool:
    """Whether this kernel offers netem (delay, loss); tried on the namespace's loopback and removed."""
    ok = _tc(host, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", check=False).returncode == 0
    if ok:
        _tc(host, "qdisc", "del", "dev", "lo", "root", check=False)
    return ok


def veth_link_file(rate: str, path: str) -> str:
    """The 4-robot two-host layout as a link file: each direction of the veth is one shared channel."""
    edges = [{"src": i, "dst": j, "channel": "A->B" if HOST_OF[i] == 0 else "B->A"}
             for i in range(4) for j in range(4) if HOST_OF[i] != HOST_OF[j]]
    with open(path, "w", encoding="utf-8") as f:
        json.dump({"rate": "inf", "channels": {"A->B": rate, "B->A": rate}, "edges": edges}, f, indent=1)
    return path


# -- runs ---------------------------------------------------------------------------------------------------
def _split(setting: str):
    alg, _, spec = setting.partition(":")
    return alg, spec or "none"


def mnist_args(setting: str, seed: int, rounds: int, eval_every: int, target: float, out: str,
               data_dir: str) -> List[str]:
    alg, spec = _split(setting)
    args = ["--algorithm", alg, "--split", "two-classes", "--rounds", str(rounds), "--eval-every", str(eval_every),
            "--stop-at", str(target), "--seed", str(seed), "--no-progress", "--out", out, "--data-dir", data_dir,
            "--label", f"{alg} {spec}", "--no-consensus-error"]
    return args + (["--compression", spec] if spec != "none" else [])


def read_rows(run: str) -> List[dict]:
    """The rows of a run's log that are whole (a run stopped by the time limit may end mid-line)."""
    rows = []
    path = os.path.join(run, "log.jsonl")
    if os.path.exists(path):
        for line in open(path, encoding="utf-8"):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return rows


KEPT = ("config.json", "log.jsonl")


def _keep(src: str, dst: str, extra: dict) -> None:
    """Copy what the page needs (config and log, not the models) into the results tree, with this
    machine's paths written relative to the checkout."""
    os.makedirs(dst, exist_ok=True)
    for name in KEPT:
        if os.path.exists(os.path.join(src, name)):
            with open(os.path.join(src, name), encoding="utf-8") as f:
                text = portable(f.read(), ROOT)
            with open(os.path.join(dst, name), "w", encoding="utf-8") as f:
                f.write(text)
    with open(os.path.join(dst, "run.json"), "w", encoding="utf-8") as f:
        json.dump(extra, f, indent=1)


def make_portable(results: str) -> None:
    """Write the machine paths of runs kept before `_keep` rewrote them relative to the checkout."""
    for folder, _, files in os.walk(results):
        for name in files:
            if name in KEPT:
                path = os.path.join(folder, name)
                with open(path, encoding="utf-8") as f:
                    text = f.read()
                if portable(text, ROOT) != text:
                    with open(path, "w", encoding="utf-8") as f:
                        f.write(portable(text, ROOT))


def veth_phase(args) -> None:
    """Each run gets two fresh emulated hosts: a run stopped by the time limit leaves robots that still
    push their last messages through the shaped link until their --timeout, and they must not share
    the link with the next run (removing the namespaces kills them)."""
    jobs = [(seed, rate, s) for seed in args.seeds for rate in args.rates for s in args.settings]
    port = 29610
    for seed, rate, setting in jobs:
        if finished(veth_dir(seed, rate, setting), veth_settings(args, seed, rate, setting)):
            continue
        port += 1
        if not on_fresh_hosts("the veth phase", lambda a, b: veth_run(args, a, b, seed, rate, setting, port)):
            return


def on_fresh_hosts(phase: str, work) -> bool:
    """`work(a, b)` on two fresh emulated hosts, removed afterwards (with anything still running in them).
    False, with the reason printed, where this machine cannot create them."""
    try:
        ctx = wire_bytes.two_hosts("cocolwl")
        a, b = ctx.__enter__()
    except wire_bytes.NetnsUnavailable as e:
        print(f"weak_links: skipping {phase}: cannot emulate two hosts: {e}", file=sys.stderr)
        return False
    try:
        work(a, b)
    finally:
        ctx.__exit__(None, None, None)
    return True


def run_mnist_team(a: wire_bytes.Host, b: wire_bytes.Host, margs: List[str], port: int, time_limit: float) -> str:
    """The 4-robot MNIST team across the two hosts; how it stopped (a failed node raises, naming it)."""
    try:
        results = wire_bytes.run_team([a, b], "examples/mnist.py", margs + ["--timeout", "60"], port,
                                      timeout=time_limit, cli=True)
    except TimeoutError:
        return f"time limit ({time_limit:g} s)"
    bad = [(k, rc, o) for k, (rc, o) in enumerate(results) if rc != 0]
    if bad:
        raise RuntimeError(f"node {bad[0][0]} exited with {bad[0][1]}:\n{bad[0][2][-3000:]}")
    return "target or rounds"


def veth_run(args, a: wire_bytes.Host, b: wire_bytes.Host, seed: int, rate: str, setting: str, port: int) -> None:
    netem = netem_available(a)
    qdiscs = [shape(h, rate) for h in (a, b)]
    out = veth_dir(seed, rate, setting)
    with tempfile.TemporaryDirectory() as tmp:
        run = os.path.join(tmp, "run")
        margs = mnist_args(setting, seed, args.rounds, args.eval_every, args.target, run, args.data_dir)
        print(f"== veth {rate} {setting} seed {seed}", flush=True)
        started = time.perf_counter()
        stopped = run_mnist_team(a, b, margs, port, args.time_limit)
        wall = time.perf_counter() - started
        _keep(run, out, {"rate": rate, "setting": setting, "seed": seed, "stopped": stopped, "wall_s": wall,
                         "netem": netem, "qdiscs": qdiscs})
    mark_done(out, veth_settings(args, seed, rate, setting), wall)
    last = (read_rows(out) or [{}])[-1]
    print(f"   round {last.get('round')}: accuracy {last.get('accuracy_mean', float('nan')):.4f} after "
          f"{last.get('training_time', float('nan')):.1f} s of training ({stopped})", flush=True)


def veth_dir(seed: int, rate: str, setting: str) -> str:
    return os.path.join(RESULTS, "veth", rate, f"{setting.replace(':', '-')}-s{seed}")


def veth_settings(args, seed, rate, setting) -> dict:
    return {"rate": rate, "setting": setting, "seed": seed, "rounds": args.rounds, "eval_every": args.eval_every,
            "target": args.target, "time_limit": args.time_limit, "consensus_error": False, "fresh_hosts": True}


def per_round(rows: List[dict], key: str) -> Optional[float]:
    last = rows[-1] if rows else None
    return last[key] / last["round"] if last and last.get("round") and key in last else None


UNSHAPED = "unshaped"  # the veth without tbf: the robots' round apart from the radio


def validation_dir(kind: str, link: str, setting: str) -> str:
    return os.path.join(RESULTS, "validate", kind, link, setting.replace(":", "-"))


def validate_phase(args) -> None:
    """Paired short runs: each setting over the unshaped veth (the robots' own round: compute, encoding,
    process scheduling, gloo's rendezvous) and over every shaped rate, evaluated only at the start and the
    end; then the simulated network with that unshaped round as --compute-time and the veth's link file.
    The model is right if adding the priced transfer to the unshaped round gives the shaped round."""
    port = 29700
    for setting in args.settings:
        for link in [UNSHAPED] + list(args.rates):
            if finished(validation_dir("gloo", link, setting), validation_settings(args, setting, link)):
                continue
            port += 1
            if not on_fresh_hosts("the validation", lambda a, b: validation_run(args, a, b, setting, link, port)):
                return
        base = per_round(read_rows(validation_dir("gloo", UNSHAPED, setting)), "training_time")
        for rate in args.rates:
            own = per_round(read_rows(validation_dir("gloo", rate, setting)), "compute_seconds")
            for kind, compute in (("sim", base), ("sim-own-compute", own)):
                if compute is not None:
                    validation_sim(args, setting, rate, kind, compute)


def validation_run(args, a: wire_bytes.Host, b: wire_bytes.Host, setting: str, link: str, port: int) -> None:
    """One short gloo run of the validation over `link` (UNSHAPED: no tbf)."""
    if link != UNSHAPED:
        for h in (a, b):
            shape(h, link)
    out = validation_dir("gloo", link, setting)
    with tempfile.TemporaryDirectory() as tmp:
        run = os.path.join(tmp, "run")
        margs = mnist_args(setting, args.seeds[0], args.validate_rounds, args.validate_rounds, 2.0, run, args.data_dir)
        print(f"== validate: gloo over {link}, {setting}", flush=True)
        started = time.perf_counter()
        stopped = run_mnist_team(a, b, margs, port, args.time_limit)
        if not stopped.startswith("target"):
            raise RuntimeError(f"the validation run over {link} ({setting}) hit the {stopped}")
        _keep(run, out, {"link": link, "setting": setting})
    mark_done(out, validation_settings(args, setting, link), time.perf_counter() - started)


def validation_settings(args, setting: str, link: str) -> dict:
    return {"link": link, "setting": setting, "rounds": args.validate_rounds, "fresh_hosts": True}


def validation_sim(args, setting: str, rate: str, kind: str, compute: float) -> None:
    """The simulated network priced on the veth's link, with `compute` seconds per robot and round."""
    out = validation_dir(kind, rate, setting)
    settings = {"rate": rate, "setting": setting, "rounds": args.validate_rounds,
                "compute_time": round(compute, 6), "overhead": round(LINK_OVERHEAD, 4)}
    simulated_job(f"validate: simulated {rate}, {setting} ({kind})", out, settings, {"rate": rate, "setting": setting},
                  lambda tmp, run: ["--robots", "4", *mnist_args(setting, args.seeds[0], args.validate_rounds,
                                                                 args.validate_rounds, 2.0, run, args.data_dir),
                                    "--link-file", veth_link_file(rate, os.path.join(tmp, "veth.json")),
                                    "--link-overhead", f"{LINK_OVERHEAD:.4f}", "--compute-time", f"{compute:.6f}"])


def simulated_job(title: str, out: str, settings: dict, info: dict, flags) -> None:
    """One `examples/mnist.py --backend sim` run (`flags(tmp, run_dir)` gives its flags), kept in `out`
    unless it already finished with `settings`."""
    if finished(out, settings):
        return
    with tempfile.TemporaryDirectory() as tmp:
        run = os.path.join(tmp, "run")
        cmd = [sys.executable, "examples/mnist.py", "--backend", "sim", "--threads", "1", *flags(tmp, run)]
        print(f"== {title}", flush=True)
        started = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True, text=True,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
        _keep(run, out, {**info, "command": _shown(cmd)})
    mark_done(out, settings, time.perf_counter() - started)


def teams_phase(args) -> None:
    for n in args.teams:
        for setting in args.team_settings:
            out = os.path.join(RESULTS, "teams", f"n{n}", setting.replace(":", "-"))
            settings = {"n": n, "setting": setting, "rates": args.team_rates, "target": args.target,
                        "rounds": args.team_rounds}
            simulated_job(f"teams N={n} {setting}", out, settings, {"n": n, "setting": setting},
                          lambda tmp, run: ["--robots", str(n), "--topology", "random",
                                            *mnist_args(setting, 0, args.team_rounds, 20, args.target, run,
                                                        args.data_dir),
                                            "--link-rate", *args.team_rates])


def _shown(cmd: Sequence[str]) -> str:
    """A command as the page shows it: paths relative to the checkout, temporary ones as placeholders."""
    return shlex.join("python" if part == sys.executable else portable(str(part), ROOT) for part in cmd)


# -- the page -------------------------------------------------------------------------------------------
def first(rows: List[dict], threshold: float, key: str) -> Optional[float]:
    for r in rows:
        if r.get("accuracy_mean", 0.0) >= threshold:
            return r.get(key) if "." not in key else r.get("simulated_times", {}).get(key.split(".", 1)[1])
    return None


def stats(values: Sequence[Optional[float]], digits: int = 0, unit: str = "") -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "not reached"
    mean = sum(got) / len(got)
    text = f"{mean:,.{digits}f}{unit}"
    if len(got) > 1:
        text += f" ({min(got):,.{digits}f}–{max(got):,.{digits}f})"
    if len(got) < len(values):
        text += f", {len(values) - len(got)} of {len(values)} not reached"
    return text


def _fmt_time(seconds: Optional[float]) -> str:
    if seconds is None:
        return "–"
    return f"{seconds / 60:.1f} min" if seconds >= 120 else f"{seconds:.0f} s"


def page(args, commands: Sequence[str]) -> str:
    lines = ["# Weak links: time to accuracy over a rate-limited link", "", "Produced by"]
    lines += [f"- `{c}`" for c in commands]
    lines += ["", f"as root, on {os.cpu_count()} CPU cores ({platform.machine()}, shared with other "
             f"jobs), {time.strftime('%Y-%m-%d')}. Data: MNIST, offline 10k test set "
             f"(`{args.data_dir}`), two-classes split. Raw logs: "
             f"`docs/results/weak_links/`.", "",
             "**Thresholds.** The paper measures bytes, not time over a link; its Table I threshold is 95 % on the "
             "full 60k MNIST. With the offline 10k set we use 90 % and 93 %, as "
             "[scaling.md](scaling.md) and [compression.md](compression.md) do.", ""]
    if os.path.exists(os.path.join(RESULTS, "accuracy_vs_time.png")):
        lines += ["![Mean accuracy against training time over each link, one line per algorithm and compressor "
                  "(seed 0)](weak_links/accuracy_vs_time.png)", "",
                  "Mean accuracy of the 4 robots against training time over each shaped link (seed 0; the "
                  "tables give all seeds). Grey lines: 90 % and 93 %.", ""]
    lines += pick_section(args) + veth_section(args) + validate_section(args) + teams_section(args)
    return "\n".join(lines) + "\n"


def _veth_runs(args, rate, setting) -> List[List[dict]]:
    return [read_rows(veth_dir(seed, rate, setting)) for seed in args.seeds
            if os.path.exists(os.path.join(veth_dir(seed, rate, setting), "done"))]


def _run_info(args, rate, setting) -> List[dict]:
    out = []
    for seed in args.seeds:
        path = os.path.join(veth_dir(seed, rate, setting), "run.json")
        if os.path.exists(path):
            out.append(json.load(open(path, encoding="utf-8")))
    return out


def _mean(values: Sequence[Optional[float]]) -> Optional[float]:
    """Mean over the seeds, or None unless every seed got there (a setting that sometimes misses is not
    a safe pick)."""
    got = [v for v in values if v is not None]
    return sum(got) / len(got) if got and len(got) == len(values) else None


def pick_section(args) -> List[str]:
    """Per link rate, the measured settings ranked by time to each threshold (mean over seeds)."""
    lines = ["## Which setting should I pick for my link?", "",
             "Derived from the measured runs below (4 robots, two hosts, mean over the seeds that ran): the "
             "fastest setting to each accuracy, and how much longer the uncompressed run of the same "
             "algorithm took (or would take: *not reached* means it was still short of the target when the "
             "run stopped).", "",
             "| link | to | fastest setting | its time | next best | uncompressed same algorithm |",
             "|---|---|---|---:|---|---:|"]
    for rate in args.rates:
        for threshold in THRESHOLDS:
            times = {}
            for setting in args.settings:
                runs = [r for r in _veth_runs(args, rate, setting) if r]
                if runs:
                    times[setting] = _mean([first(r, threshold, "training_time") for r in runs])
            ranked = sorted((t, s) for s, t in times.items() if t is not None)
            if not times:
                continue
            if not ranked:
                lines.append(f"| {rate} | {threshold:.0%} | none reached it | – | – | – |")
                continue
            best_t, best = ranked[0]
            nxt = f"{ranked[1][1]} ({_fmt_time(ranked[1][0])})" if len(ranked) > 1 else "–"
            plain = f"{_split(best)[0]}:none"
            if plain == best:
                versus = "(is uncompressed)"
            elif plain in times and times[plain] is not None:
                versus = f"{_fmt_time(times[plain])} ({times[plain] / best_t:.1f}× longer)"
            else:
                versus = "not reached" if plain in times else "not run"
            lines.append(f"| {rate} | {threshold:.0%} | {best} | {_fmt_time(best_t)} | {nxt} | {versus} |")
    return lines + [""]


def _used(args) -> dict:
    """The veth settings the stored runs were made with (the page describes those, not this call's flags)."""
    for rate in args.rates:
        for setting in args.settings:
            for seed in args.seeds:
                done = os.path.join(veth_dir(seed, rate, setting), "done")
                if os.path.exists(done):
                    return json.load(open(done, encoding="utf-8"))["settings"]
    return {"rounds": args.rounds, "eval_every": args.eval_every, "target": args.target, "time_limit": args.time_limit}


def veth_section(args) -> List[str]:
    used = _used(args)
    lines = ["## Measured: 4 robots, two hosts, a shaped link", "",
             "ring(4), ranks 0,1 on host A and 2,3 on host B: the edges 1–2 and 3–0 cross the veth pair, whose two "
             "ends are rate-limited with `tc qdisc … tbf rate R` (token bucket of 20 ms, queue of "
             f"{TC_LATENCY}: packets wait instead of being dropped). netem (delay, loss): "
             f"{_netem_text(args)}. Time = `training_time`, the run's wall clock minus its evaluations "
             "(gathering every model on rank 0 for the consensus error is instrumentation, not training); "
             "a run stops at the first evaluation (every "
             f"{used['eval_every']} rounds) reaching {used['target']:.0%}, at {used['rounds']} rounds, or after "
             f"{used['time_limit']:g} s. The runs pass `--no-consensus-error`: gathering every model on rank 0 "
             "at each evaluation would put two whole models through the link each time, monitoring traffic "
             "that a team in the field would not send. Every run gets two fresh emulated hosts: the robots of "
             "a run stopped by the time limit keep pushing their last messages through the shaped link until "
             "their own timeout, and must not share it with the next run.", "",
             "| link | algorithm | compression | seeds | time to 90 % | time to 93 % | s per round | compute | "
             "communication | MB to 93 % (all robots) | final accuracy |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for rate in args.rates:
        for setting in args.settings:
            runs = [r for r in _veth_runs(args, rate, setting) if r]
            if not runs:
                continue
            alg, spec = _split(setting)
            t90 = [first(r, 0.90, "training_time") for r in runs]
            t93 = [first(r, 0.93, "training_time") for r in runs]
            mb93 = [None if (b := first(r, 0.93, "bytes")) is None else b / 1e6 for r in runs]
            per = [per_round(r, "training_time") for r in runs]
            comp = [per_round(r, "compute_seconds") for r in runs]
            comm = [per_round(r, "communication_seconds") for r in runs]
            final = [r[-1]["accuracy_mean"] for r in runs]
            lines.append(f"| {rate} | {alg} | {spec} | {len(runs)} | {stats(t90, 0, ' s')} | {stats(t93, 0, ' s')} | "
                         f"{stats(per, 3)} | {stats(comp, 3)} | {stats(comm, 3)} | {stats(mb93, 1)} | "
                         f"{stats(final, 4)} |")
    stopped = [(rate, s, i) for rate in args.rates for s in args.settings for i in _run_info(args, rate, s)
               if i.get("stopped", "").startswith("time limit")]
    if stopped:
        lines += ["", "Stopped by the time limit before the target: " + "; ".join(
            f"{rate} {s} seed {i['seed']}" for rate, s, i in stopped) + "."]
    return lines + [""]


def _netem_text(args) -> str:
    infos = [i for rate in args.rates for s in args.settings for i in _run_info(args, rate, s)]
    if not infos:
        return "not probed"
    had = sorted({bool(i.get("netem")) for i in infos})
    return ("available and used" if had == [True] else
            "not offered by this kernel (`tc qdisc add … netem` fails), so every run here is rate-limited only, "
            "without added delay or loss" if had == [False] else "available on some runs only")


def validate_section(args) -> List[str]:
    lines = ["## The link model against the shaped link", "",
             "Paired short runs of the same 4 robots (seed 0, "
             f"{args.validate_rounds} rounds, evaluated only at the start and the end), one after another on "
             "two fresh emulated hosts each: over the **unshaped** veth (the robots' own round: compute, "
             "encoding, gloo's rendezvous, process scheduling of 4 robots on this machine's cores) and over "
             "each shaped rate. The simulated network then prices the same run with `--compute-time` = the "
             "unshaped round and a link file of the veth (`benchmarks/weak_links.py: veth_link_file`: the two "
             "crossing edges of each direction share one transmitter at the shaped rate, edges inside a host "
             f"are unlimited), `--link-overhead {LINK_OVERHEAD:.4f}`: {TCP_FRAMING:.4f} for the 66 bytes of "
             "Ethernet/IP/TCP headers per 1448-byte segment, which tbf counts, and "
             f"{TCP_ACKS:.4f} for the ACKs of the opposite direction's data (one 66-byte ACK per two segments; "
             "the exchanges are symmetric). A second pricing uses the shaped run's own compute per round "
             "(`compute_seconds`: local steps only; while a robot waits on a slow link the others have the "
             "cores, so this is its uncontended compute). Seconds per round = training_time (or simulated_time) "
             "/ rounds.", "",
             "| setting | unshaped s/round | link | measured s/round | the 3-seed runs above | simulated (unshaped "
             "round) | error | simulated (shaped run's compute) | error |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    errors: List[tuple] = []
    own_errors: List[tuple] = []
    link_bound: List[tuple] = []  # rows where the link, not the robots, sets the pace
    for setting in args.settings:
        base = per_round(read_rows(validation_dir("gloo", UNSHAPED, setting)), "training_time")
        for rate in args.rates:
            measured = per_round(read_rows(validation_dir("gloo", rate, setting)), "training_time")
            simulated = per_round(read_rows(validation_dir("sim", rate, setting)), "simulated_time")
            own = per_round(read_rows(validation_dir("sim-own-compute", rate, setting)), "simulated_time")
            if base is None or measured is None or simulated is None:
                continue
            errors.append((abs(simulated / measured - 1), rate, setting))
            if own is not None:
                own_errors.append((abs(own / measured - 1), rate, setting))
                compute = per_round(read_rows(validation_dir("gloo", rate, setting)), "compute_seconds") or 0.0
                if own - compute >= own / 2:  # the priced transfer is at least half the round
                    link_bound.append((abs(own / measured - 1), rate, setting))
            own_cells = "– | –" if own is None else f"{own:.3f} | {own / measured - 1:+.0%}"
            seeds = [per_round(r, "training_time") for r in _veth_runs(args, rate, setting) if r]
            spread = stats(seeds, 3) if seeds else "–"
            lines.append(f"| {setting} | {base:.3f} | {rate} | {measured:.3f} | {spread} | {simulated:.3f} | "
                         f"{simulated / measured - 1:+.0%} | {own_cells} |")
    for name, errs in (("the unshaped round", errors), ("the shaped run's compute", own_errors),
                       ("the shaped run's compute, rows where the priced transfer is at least half the round",
                        link_bound)):
        if errs:
            worst = max(errs)
            lines += ["", f"Priced with {name}: {sum(e <= 0.15 for e, _, _ in errs)} of {len(errs)} within "
                          f"15 % (the target); largest error {worst[0]:.0%} ({worst[2]} at {worst[1]})."]
    if errors:
        lines += ["", "Where a round lasts a few tens of milliseconds, the measurement itself is set by the "
                      "scheduling of 4 robot processes (and the other jobs) on this machine's "
                      f"{os.cpu_count()} cores, not by the link: the unshaped rounds above are not always the "
                      "fastest. A team of real robots, one computer each, has no such contention."]
    return lines + [""]


def teams_section(args) -> List[str]:
    lines = ["## Simulated: Table I-sized teams", "",
             "The scaling benchmark's setting (random graph with algebraic connectivity 1 ± 0.01, two-classes "
             "split, seed 0) on the simulated network, every run priced on each link at once "
             f"(`--link-rate {' '.join(args.team_rates)}`, unicast: a robot sends to its neighbours one after "
             "another; compute: measured here, the team's local-step time divided by N). Time to "
             f"{args.target:.0%} mean accuracy (first evaluation, every 20 rounds):", "",
             "| N | algorithm | compression | rounds | MB (all robots) | " + " | ".join(
                 f"time at {r}" for r in args.team_rates) + " |",
             "|---:|---|---|---:|---:|" + "---:|" * len(args.team_rates)]
    for n in args.teams:
        for setting in args.team_settings:
            rows = read_rows(os.path.join(RESULTS, "teams", f"n{n}", setting.replace(":", "-")))
            if not rows:
                continue
            alg, spec = _split(setting)
            hit = next((r for r in rows if r.get("accuracy_mean", 0) >= args.target), None)
            if hit is None:
                lines.append(f"| {n} | {alg} | {spec} | not reached in {rows[-1]['round']} | – | "
                             + " | ".join("–" for _ in args.team_rates) + " |")
                continue
            times = [_fmt_time(hit.get("simulated_times", {}).get(r)) for r in args.team_rates]
            lines.append(f"| {n} | {alg} | {spec} | {hit['round']} | {hit['bytes'] / 1e6:,.0f} | " + " | ".join(times)
                         + " |")
    return lines + [""]


def plot(args) -> Optional[str]:
    """Accuracy against training time, one panel per link rate, one line per setting (seed 0)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    rates = [r for r in args.rates if any(_veth_runs(args, r, s) for s in args.settings)]
    if not rates:
        return None
    fig, axes = plt.subplots(1, len(rates), figsize=(4.2 * len(rates), 3.4), squeeze=False, sharey=True)
    for ax, rate in zip(axes[0], rates):
        first_runs = {s: runs[0] for s in args.settings if (runs := [r for r in _veth_runs(args, rate, s) if r])}
        longest = max(r[-1]["training_time"] for r in first_runs.values())
        scale, unit = (60.0, "min") if longest > 180 else (1.0, "s")
        for setting, rows in first_runs.items():
            ax.plot([r["training_time"] / scale for r in rows], [r["accuracy_mean"] for r in rows],
                    label=setting.replace(":", " ", 1), marker=".")
        for t in THRESHOLDS:
            ax.axhline(t, color="grey", lw=0.5, ls=":")
        ax.set_title(f"link {rate}")
        ax.set_xlabel(f"training time ({unit})")
        ax.set_ylim(0.5, 1.0)
    axes[0][0].set_ylabel("mean accuracy")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path = os.path.join(RESULTS, "accuracy_vs_time.png")
    os.makedirs(RESULTS, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: Optional[Sequence[str]] = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phase", nargs="+", choices=["veth", "validate", "teams"], default=["veth", "validate", "teams"])
    ap.add_argument("--rates", nargs="+", default=["1mbit", "10mbit", "100mbit"], help="veth link rates (tc syntax)")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), help="algorithm:compression pairs")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, default=400, help="veth runs: round cap")
    ap.add_argument("--eval-every", type=int, default=10)
    ap.add_argument("--target", type=float, default=0.93, help="runs stop at this mean accuracy")
    ap.add_argument("--time-limit", type=float, default=420.0, help="veth runs: seconds before a run is stopped")
    ap.add_argument("--validate-rounds", type=int, default=30)
    ap.add_argument("--teams", nargs="+", type=int, default=[10, 20, 50, 100])
    ap.add_argument("--team-settings", nargs="+", default=["cocol:none", "cocol:sign", "dinno:none", "dinno:qsgd:8"])
    ap.add_argument("--team-rates", nargs="+", default=["1mbit", "10mbit"])
    ap.add_argument("--team-rounds", type=int, default=1000)
    ap.add_argument("--data-dir", default=None, help=f"MNIST directory (default: {DATA} beside the checkout)")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--produced-by", action="append", default=None, metavar="COMMAND",
                    help="a command that produced the stored runs, to print on the page (repeat for several; "
                         "default: this one)")
    args = ap.parse_args(argv)
    # the runs start in the checkout: a --data-dir given from elsewhere is rewritten relative to it
    args.data_dir = DATA if args.data_dir is None else os.path.relpath(os.path.abspath(args.data_dir), ROOT)
    if not args.report_only:
        if "veth" in args.phase:
            veth_phase(args)
        if "validate" in args.phase:
            validate_phase(args)
        if "teams" in args.phase:
            teams_phase(args)
    make_portable(RESULTS)
    this = list(sys.argv[1:] if argv is None else argv)
    shown = args.produced_by or ["python benchmarks/weak_links.py" + (" " + shlex.join(this) if this else "")]
    plot(args)
    text = page(args, shown)
    with open(PAGE, "w", encoding="utf-8") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
