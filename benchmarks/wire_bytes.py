"""Bytes on the wire vs the ByteCounter: two emulated hosts (network namespaces) joined by a veth pair.

    sudo python benchmarks/wire_bytes.py                   # quadratic demo only
    sudo python benchmarks/wire_bytes.py --mnist           # also a short 2+2-robot MNIST run

Needs root and `ip` (iproute2). Two network namespaces (random suffix) are created, joined by one veth
pair, 10.231.7.1/24 in "host" A and 10.231.7.2/24 in "host" B, IPv6 off (no neighbour-discovery noise),
no default route: nothing outside the two namespaces is reachable. Each run starts `cocol-dist run
--nnodes 2 --node-rank K --ifname VETH` in each namespace with 2 robots (ranks 0,1 in A, 2,3 in B) on a
ring(4), so only the edges 1-2 and 3-0 cross the link. The veth counters of A (psutil inside the
namespace) are read before and after each run and compared with what the ByteCounter says crossed.

A zero-round run measures the fixed cost (torchrun's rendezvous, the TCPStore, gloo's full-mesh
connection set-up and teardown, TCP handshakes, ARP); it is subtracted from the other runs before the
ratio is taken. Writes docs/results/wire_bytes.md (and prints it). The namespaces are always removed.

`two_hosts()` and `run_team()` are also used by tests/test_multihost.py.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import List, Optional, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUBNET = "10.231.7"           # private /24 used only on our own veth pair
HEADER_BYTES = 48             # cocol_dist.network.HEADER_BYTES (kept literal: no torch import needed here)
HELLO_BYTES = 256             # cocol_dist.network.HELLO_BYTES: once per directed edge and channel
GLOO_PREAMBLES_PER_MESSAGE = 3  # 1 gloo send per message x 3 ops (send-ready, recv-ready, data)
FRAMING_BEFORE = 778          # bytes of framing per message with two sends per message (protocol 1, 2026-12-13)


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, no `ip`, EPERM, ...)."""


@dataclass(frozen=True)
class Host:
    ns: str       # network namespace name
    ifname: str   # the veth end inside it
    addr: str     # its IPv4 address (/24)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def _remove_namespace(ns: str) -> None:
    """Kill what still runs inside `ns` (only processes started there by us), then delete it; deleting
    the namespace also destroys its veth end and hence the pair."""
    pids = _ip("netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
            os.kill(int(pid), signal.SIGKILL)
    _ip("netns", "del", ns, check=False)


@contextlib.contextmanager
def two_hosts(prefix: str = "cocol"):
    """Yield (A, B): two fresh network namespaces joined by a veth pair. Raises NetnsUnavailable, with the
    reason, when they cannot be created; always removes what it created."""
    if shutil.which("ip") is None:
        raise NetnsUnavailable("the `ip` command (iproute2) is not installed")
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        raise NetnsUnavailable(f"network namespaces need root (euid is {os.geteuid()})")
    suffix = secrets.token_hex(3)
    a = Host(f"{prefix}-a-{suffix}", f"cva{suffix}", f"{SUBNET}.1")
    b = Host(f"{prefix}-b-{suffix}", f"cvb{suffix}", f"{SUBNET}.2")
    created: List[str] = []
    try:
        try:
            for h in (a, b):
                _ip("netns", "add", h.ns)
                created.append(h.ns)
                # no IPv6 on the new link: router solicitations / MLD reports would pollute the counters
                subprocess.run(["ip", "netns", "exec", h.ns, "sysctl", "-q", "-w",
                                "net.ipv6.conf.all.disable_ipv6=1", "net.ipv6.conf.default.disable_ipv6=1"],
                               capture_output=True, timeout=30)
            _ip("link", "add", a.ifname, "netns", a.ns, "type", "veth", "peer", "name", b.ifname, "netns", b.ns)
            for h in (a, b):
                _ip("-n", h.ns, "addr", "add", f"{h.addr}/24", "dev", h.ifname)
                _ip("-n", h.ns, "link", "set", "lo", "up")
                _ip("-n", h.ns, "link", "set", h.ifname, "up")
        except subprocess.CalledProcessError as e:
            raise NetnsUnavailable(f"`{shlex.join(e.cmd)}` failed: {(e.stderr or '').strip() or e}") from None
        except OSError as e:
            raise NetnsUnavailable(f"cannot run ip: {e}") from None
        yield a, b
    finally:
        for ns in reversed(created):
            _remove_namespace(ns)


def counters(host: Host) -> dict:
    """The veth counters of `host`, read by psutil inside its namespace."""
    code = ("import json, psutil; c = psutil.net_io_counters(pernic=True)[%r]; print(json.dumps(c._asdict()))"
            % host.ifname)
    out = subprocess.run(["ip", "netns", "exec", host.ns, sys.executable, "-c", code], capture_output=True,
                         text=True, check=True, timeout=60)
    return json.loads(out.stdout)


def node_command(host: Host, node_rank: int, master: Host, port: int, script: str, script_args: Sequence[str],
                 robots: int = 2, nnodes: int = 2, cli: bool = False) -> List[str]:
    """`ip netns exec NS` + torchrun (cli=False) or `cocol-dist run` (cli=True) for one emulated host."""
    if cli:
        launch = [sys.executable, "-m", "cocol_dist", "run", "--robots", str(robots), "--nnodes", str(nnodes),
                  "--node-rank", str(node_rank), "--master-addr", master.addr, "--master-port", str(port),
                  "--ifname", host.ifname]
    else:
        launch = [sys.executable, "-m", "torch.distributed.run", "--nnodes", str(nnodes), "--node_rank",
                  str(node_rank), "--nproc_per_node", str(robots), "--master_addr", master.addr,
                  "--master_port", str(port)]
    return ["ip", "netns", "exec", host.ns] + launch + [script] + [str(x) for x in script_args]


def run_team(hosts: Sequence[Host], script: str, script_args: Sequence[str], port: int, timeout: float = 150.0,
             robots: int = 2, cli: bool = False) -> List[tuple]:
    """Start one node per host (node rank = position, master = hosts[0]), wait for all; return
    [(exit code, output)] per host. On timeout every node is killed and TimeoutError names the outputs."""
    procs, logs = [], []
    try:
        for k, h in enumerate(hosts):
            log = tempfile.TemporaryFile(mode="w+")
            logs.append(log)
            env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME=h.ifname,
                       PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
            cmd = node_command(h, k, hosts[0], port, script, script_args, robots=robots, nnodes=len(hosts),
                               cli=cli)
            procs.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True))
        deadline = time.monotonic() + timeout
        codes = []
        for p in procs:
            try:
                codes.append(p.wait(timeout=max(0.1, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                codes.append(None)
        outputs = []
        for log in logs:
            log.seek(0)
            outputs.append(log.read())
        if None in codes:
            raise TimeoutError(f"node(s) {[k for k, c in enumerate(codes) if c is None]} still running after "
                               f"{timeout:g} s; outputs:\n" + "\n".join(f"--- node {k} ---\n{o[-3000:]}"
                                                                       for k, o in enumerate(outputs)))
        return list(zip(codes, outputs))
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for log in logs:
            log.close()


# -- the benchmark --------------------------------------------------------------------------------------
def _measure(a: Host, b: Host, script: str, args: Sequence[str], port: int, timeout: float) -> dict:
    before = counters(a)
    started = time.perf_counter()
    results = run_team([a, b], script, args, port, timeout=timeout, cli=True)
    wall = time.perf_counter() - started
    after = counters(a)
    for k, (rc, out) in enumerate(results):
        if rc != 0:
            raise RuntimeError(f"node {k} exited with {rc}:\n{out[-3000:]}")
    delta = {k: after[k] - before[k] for k in ("bytes_sent", "bytes_recv", "packets_sent", "packets_recv")}
    return {"wire": delta["bytes_sent"] + delta["bytes_recv"], "packets": delta["packets_sent"] + delta["packets_recv"],
            "tx": delta["bytes_sent"], "rx": delta["bytes_recv"], "wall": wall, "output": results[0][1]}


def quadratic_counted(rounds: int, dim: int) -> dict:
    """What the ByteCounters say crossed the link (both directions) for cocol on ring(4), ranks 0,1 | 2,3.

    Per round every rank sends one message (2 float64 vectors of `dim`, each padded to 8 bytes, + header)
    to each of its two neighbours; the directed edges 1->2, 0->3, 2->1, 3->0 cross, and each carries one
    hello first. With --print-every = rounds there is one monitoring gather at the end: ranks 2 and 3 each
    send one float64 (+ header) to rank 0."""
    message = 2 * ((dim * 8 + 7) // 8 * 8) + HEADER_BYTES
    algo = rounds * 4 * message + (4 * HELLO_BYTES if rounds else 0)
    monitor = 2 * (8 + HEADER_BYTES) if rounds > 0 else 0
    return {"algo": algo, "monitor": monitor, "messages": rounds * 4 + (2 + 4 if rounds else 0),
            "rank0": rounds * 2 * message}


def _rank0_bytes(output: str) -> Optional[int]:
    lines = [line for line in output.splitlines() if "bytes sent by rank 0" in line]
    return int(lines[-1].rsplit("=", 1)[1].replace(",", "")) if lines else None


def _mnist_counted(out_dir: str) -> dict:
    """Crossing bytes of a 2+2 MNIST run from its log.jsonl (bytes and monitor_bytes are summed over the
    four robots). Ring(4), equal messages on every edge: half of the directed edges cross, so half of the
    algorithm bytes. Monitoring: ranks 1, 2, 3 each send the same gathers to rank 0; those of 2 and 3
    cross. A row's monitor_bytes predate that evaluation's own gathers, so the per-evaluation amount is
    taken from row 1 (one evaluation, three senders) and multiplied by the number of evaluations."""
    rows = [json.loads(line) for line in open(os.path.join(out_dir, "log.jsonl"), encoding="utf-8") if line.strip()]
    last = rows[-1]
    per_eval_per_sender = rows[1]["monitor_bytes"] / 3
    return {"algo": last["bytes"] // 2 + 4 * HELLO_BYTES,  # + one hello per crossing directed edge
            "monitor": int(round(len(rows) * 2 * per_eval_per_sender)),
            "rounds": last["round"], "evals": len(rows), "algo_total": last["bytes"],
            "uncompressed": last.get("uncompressed_bytes", last["bytes"]) // 2,
            "messages": 4 * last["round"] + 2 * 2 * len(rows) + 4,  # 4 per round, 2 gathers x 2, hellos
            "accuracy": last.get("accuracy_mean")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, nargs="+", default=[100, 400], help="quadratic runs (besides 0)")
    ap.add_argument("--dim", type=int, default=10)
    ap.add_argument("--mnist", action="store_true", help="also a 20-round 2+2-robot MNIST run")
    ap.add_argument("--mnist-rounds", type=int, default=20)
    ap.add_argument("--mnist-compression", nargs="+", default=["none", "qsgd:8", "topk:0.01"],
                    help="one MNIST run per --compression spec")
    ap.add_argument("--timeout", type=float, default=300.0, help="per run, seconds")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results", "wire_bytes.md"))
    args = ap.parse_args(argv)

    rows, port = [], 29500
    try:
        ctx = two_hosts("cocolwb")
        a, b = ctx.__enter__()
    except NetnsUnavailable as e:
        sys.exit(f"wire_bytes: cannot emulate two hosts: {e}")
    try:
        print(f"namespaces {a.ns} ({a.addr}, {a.ifname}) <-> {b.ns} ({b.addr}, {b.ifname})", flush=True)
        for rounds in [0] + sorted(args.rounds):
            port += 1
            qargs = ["--algorithm", "cocol", "--rounds", str(rounds), "--dim", str(args.dim),
                     "--print-every", str(max(rounds, 1))]
            m = _measure(a, b, "examples/quadratic.py", qargs, port, args.timeout)
            c = quadratic_counted(rounds, args.dim)
            r0 = _rank0_bytes(m["output"])
            if rounds and r0 != c["rank0"]:
                raise RuntimeError(f"rank 0 printed {r0} bytes, expected {c['rank0']}")
            rows.append(dict(run=f"quadratic d={args.dim}", rounds=rounds, **m, counted=c["algo"],
                             monitor=c["monitor"], messages=c["messages"]))
            print(f"quadratic rounds={rounds}: wire {m['wire']:,} B in {m['packets']:,} packets, counted "
                  f"{c['algo']:,} + monitor {c['monitor']:,}, {m['wall']:.1f} s", flush=True)
        for spec in args.mnist_compression if args.mnist else []:
            port += 1
            with tempfile.TemporaryDirectory() as tmp:
                out_dir = os.path.join(tmp, "mnist")
                margs = ["--algorithm", "cocol", "--split", "two-classes", "--rounds", str(args.mnist_rounds),
                         "--eval-every", "10", "--no-progress", "--out", out_dir, "--compression", spec]
                m = _measure(a, b, "examples/mnist.py", margs, port, args.timeout)
                c = _mnist_counted(out_dir)
            rows.append(dict(run=f"mnist two-classes, {spec}", rounds=c["rounds"], **m, counted=c["algo"],
                             monitor=c["monitor"], messages=c["messages"], uncompressed=c["uncompressed"]))
            print(f"mnist rounds={c['rounds']}: wire {m['wire']:,} B, counted {c['algo']:,} + monitor "
                  f"{c['monitor']:,}, {m['wall']:.1f} s", flush=True)
    finally:
        ctx.__exit__(None, None, None)

    text = _report(rows, args, sys.argv if argv is None else ["benchmarks/wire_bytes.py"] + list(argv))
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(text)
    print(text)


def _report(rows: List[dict], args, argv) -> str:
    base = rows[0]
    cmd = "python " + " ".join(shlex.quote(x) for x in [os.path.relpath(argv[0], ROOT) if os.path.isabs(argv[0])
                                                         else argv[0]] + list(argv[1:]))
    lines = [
        "# Bytes on the wire vs the ByteCounter (two emulated hosts)", "",
        f"Produced by `{cmd}` (as root) on {os.cpu_count()} CPU cores ({platform.machine()}, "
        f"{platform.system()} {platform.release()}), {time.strftime('%Y-%m-%d')}.", "",
        "Two network namespaces joined by a veth pair (10.231.7.1/24 | 10.231.7.2/24, IPv6 off), one "
        "`cocol-dist run --robots 2 --nnodes 2 --node-rank K --ifname VETH` per namespace: 4 robots on "
        "ring(4), ranks 0,1 in A and 2,3 in B, CoCoL. Only the edges 1–2 and 3–0 cross the link.",
        "", "* **wire** = tx + rx bytes of A's veth end (psutil inside the namespace, before/after the run): "
        "Ethernet + IP + TCP headers, ACKs, gloo's own framing, and everything else (rendezvous, TCPStore, "
        "gloo connection set-up, broadcasts) — veth counts frames without preamble/FCS.",
        "* **fixed** = the zero-round run (rendezvous, TCPStore, gloo full-mesh connect, shutdown, "
        f"TCP handshakes, ARP): {base['wire']:,} bytes in {base['packets']:,} packets. It is "
        "subtracted from every other run.",
        "* **counted** = what the ByteCounters say crossed (both directions): algorithm bytes (payload + 48-byte "
        "header per message, and the one 256-byte hello per crossing directed edge) of the crossing edges, "
        "compressed where the run says so; **monitor** = the crossing monitoring gathers (ranks 2, 3 "
        "→ rank 0), kept out of the algorithm figures by cocol_dist.",
        "* **ratio** = (wire − fixed) / (counted + monitor). **wall s** includes both torchruns' start-up "
        "(not a speed measurement; byte counts do not depend on load).", "",
        "| run | rounds | wire bytes | packets | wire − fixed | counted (algo) | monitor | ratio | "
        "extra bytes per counted message | wall s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        net = r["wire"] - base["wire"]
        counted = r["counted"] + r["monitor"]
        ratio = f"{net / counted:.2f}" if counted else "–"
        per_msg = f"{(net - counted) / r['messages']:.0f}" if r.get("messages") else "–"
        lines.append(f"| {r['run']} | {r['rounds']} | {r['wire']:,} | {r['packets']:,} | {net:,} | "
                     f"{r['counted']:,} | {r['monitor']:,} | {ratio} | {per_msg} | {r['wall']:.1f} |")
    q = [r for r in rows if r["run"].startswith("quadratic") and r["rounds"]]
    if len(q) >= 2:
        lo, hi = q[0], q[-1]
        dr = hi["rounds"] - lo["rounds"]
        wire_pr = (hi["wire"] - lo["wire"]) / dr
        cnt_pr = (hi["counted"] - lo["counted"]) / dr
        pk_pr = (hi["packets"] - lo["packets"]) / dr
        lines += ["", f"**Per round** (slope between the {lo['rounds']}- and {hi['rounds']}-round runs, "
                  f"no fixed cost at all): {wire_pr:,.0f} wire bytes in {pk_pr:.1f} packets for "
                  f"{cnt_pr:,.0f} counted bytes (4 crossing messages of {cnt_pr / 4:,.0f} B): ratio "
                  f"{wire_pr / cnt_pr:.2f}, i.e. {(wire_pr - cnt_pr) / 4:,.0f} bytes of framing per message "
                  f"({pk_pr / 4:.1f} packets per message; {FRAMING_BEFORE} bytes with the two sends per message "
                  f"of protocol 1: {((wire_pr - cnt_pr) / 4) / FRAMING_BEFORE:.2f}×). Of those, "
                  f"{GLOO_PREAMBLES_PER_MESSAGE * 48} bytes "
                  f"are gloo preambles ({GLOO_PREAMBLES_PER_MESSAGE} × 48 B, see below) and the remaining "
                  f"{(wire_pr - cnt_pr) / 4 - GLOO_PREAMBLES_PER_MESSAGE * 48:,.0f} bytes are "
                  f"{((wire_pr - cnt_pr) / 4 - GLOO_PREAMBLES_PER_MESSAGE * 48) / (pk_pr / 4):.1f} bytes per "
                  f"frame of Ethernet + IPv4 + TCP headers (14 + 20 + 32 = 66 expected)."]
    lines += ["", "Where the extra bytes come from: each cocol_dist message is one gloo send (the 48-byte "
              "header and the payload in one buffer; protocol 1 sent the header and the payload apart, "
              "twice the framing), and each gloo TCP unbound-buffer send is a small rendezvous: "
              "NOTIFY_SEND_READY from the sender, NOTIFY_RECV_READY from the receiver, then SEND_UNBOUND_BUFFER "
              "with the data, each preceded by gloo's 48-byte preamble (six size_t: nbytes, opcode, slot, "
              "offset, length, roffset; gloo/transport/tcp/pair.h). Each piece is usually its own TCP segment "
              "with 66 bytes of Ethernet + IPv4 + TCP (timestamps) headers, plus pure ACKs. For small messages "
              "this framing dominates; for large ones (MNIST, ~227 kB per message) it is negligible. veth "
              "uses TSO/GSO, so a large write is counted as a few big frames: on a real 1500-MTU Ethernet link "
              "add ≈ 66 bytes per 1448 payload bytes (~4.6 %) plus ACKs (and 20 bytes of preamble/IFG per "
              "frame that no counter sees). The fixed cost and the MNIST run also contain a few uncounted gloo "
              "broadcasts (cocol_dist.runtime.broadcast_int: the run stamp, the stop decision per "
              "evaluation).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
