"""A link model for the simulated network: what a round would have cost in time over a real radio.

The simulated network counts every byte a robot hands to the wire but has no wire. A `LinkModel` says
what the wire is (a rate in bit/s and a one-way delay per directed edge, and which edges share one
transmitter), and a `TeamClock` advances one clock per robot through the rounds:

    ready_i  = clock_i + compute_i                       (the robot's local steps)
    a message i -> j leaves when i is ready and its transmitter is free, takes 8·bytes·(1+overhead)/rate,
    and arrives one delay (per exchange of the round) later
    clock_i' = max(last send of i done, last message to i arrived)

so a robot starts its next round as soon as its own messages are out and its neighbours' are in, as a
gloo process does (it waits only for its neighbours, not for the whole team). `simulated_time` is the
slowest robot's clock. Two media:

- ``unicast`` (default): a robot's radio sends to its neighbours one after another, as point-to-point
  links (TCP, a mesh of unicast Wi-Fi frames) do;
- ``broadcast``: one transmission per round reaches every neighbour at once (a shared radio medium); it
  takes as long as the largest of the round's messages at the slowest of the robot's links.

Edges that share a transmitter (two robots behind one access point, the hosts of a shaped veth pair)
name the same ``channel`` in a link file: their transmissions then queue one after another. Not modelled:
collisions and interference between nearby radios, packet loss and retransmission, TCP slow start.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

MEDIA = ("unicast", "broadcast")

_RATE_UNITS = {"": 1.0, "bit": 1.0, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9}
_DELAY_UNITS = {"": 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
_RATE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*([kmg]?bit)?(?:/s|ps)?\s*$", re.IGNORECASE)
_DELAY = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*(s|ms|us)?\s*$", re.IGNORECASE)


class LinkError(ValueError):
    """A link setting that cannot be understood (names the value and the accepted forms)."""


def parse_rate(text: object) -> float:
    """Bits per second from `10mbit`, `1.5Mbit/s`, `500kbit`, `2e6` (bit/s) or `inf` (no limit).

    Units are decimal and in bits, as tc writes them: 1mbit = 10^6 bit/s."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        s = str(text).strip().lower()
        if s in ("inf", "infinite", "unlimited"):
            return math.inf
        m = _RATE.match(s)
        if m is None:
            raise LinkError(f"link rate {text!r}: expected a number with an optional unit bit, kbit, mbit or "
                            f"gbit (per second, decimal: 1mbit = 1e6 bit/s), or 'inf'")
        value = float(m.group(1)) * _RATE_UNITS[(m.group(2) or "").lower()]
    if not value > 0:
        raise LinkError(f"link rate {text!r}: must be > 0 bit/s")
    return value


def parse_delay(text: object) -> float:
    """Seconds from `20ms`, `0.2s`, `150us` or a plain number of seconds."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        m = _DELAY.match(str(text).strip().lower())
        if m is None:
            raise LinkError(f"link delay {text!r}: expected a number with an optional unit s, ms or us")
        value = float(m.group(1)) * _DELAY_UNITS[(m.group(2) or "").lower()]
    if not (value >= 0 and math.isfinite(value)):
        raise LinkError(f"link delay {text!r}: must be a finite number of seconds >= 0")
    return value


def rate_label(bits_per_second: float) -> str:
    """`10mbit` for 1e7: the short form used in logs and result tables."""
    if math.isinf(bits_per_second):
        return "inf"
    for unit, scale in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        if bits_per_second >= scale:
            return f"{bits_per_second / scale:g}{unit}"
    return f"{bits_per_second:g}bit"


@dataclass(frozen=True)
class Link:
    """One directed edge: rate in bit/s, one-way delay in s, and the transmitter it uses (None: the
    sender's own radio)."""
    rate: float
    delay: float = 0.0
    channel: Optional[str] = None


class LinkModel:
    """Every directed edge's link: a default, optionally overridden per edge (from a link file)."""

    def __init__(self, rate: object, delay: object = 0.0, medium: str = "unicast", overhead: float = 0.0,
                 edges: Optional[Mapping[Tuple[int, int], Link]] = None):
        if medium not in MEDIA:
            raise LinkError(f"link medium {medium!r}: expected one of {', '.join(MEDIA)}")
        if not (overhead >= 0 and math.isfinite(overhead)):
            raise LinkError(f"link overhead {overhead!r}: must be a fraction >= 0 (0.05 = 5 % framing)")
        self.default = Link(parse_rate(rate), parse_delay(delay))
        self.medium = medium
        self.overhead = float(overhead)
        self.edges: Dict[Tuple[int, int], Link] = dict(edges or {})

    def link(self, src: int, dst: int) -> Link:
        return self.edges.get((src, dst), self.default)

    def transfer_seconds(self, nbytes: int, link: Link) -> float:
        """Time on the air of `nbytes` of counted message bytes (framing added as `overhead`)."""
        return 0.0 if math.isinf(link.rate) else 8.0 * nbytes * (1.0 + self.overhead) / link.rate

    @classmethod
    def from_file(cls, path: str, rate: object = None, delay: object = None, medium: Optional[str] = None,
                  overhead: Optional[float] = None) -> "LinkModel":
        """A link file (JSON) names the defaults and any per-edge values; explicit arguments win::

            {"rate": "10mbit", "delay": "5ms", "medium": "unicast", "overhead": 0.0,
             "channels": {"A->B": "1mbit"},
             "edges": [{"src": 1, "dst": 2, "channel": "A->B"},
                       {"src": 0, "dst": 3, "rate": "2mbit", "delay": "40ms"}]}

        An edge that names a channel takes the channel's rate (unless it gives its own) and queues behind
        every other edge on that channel. Edges are directed; list both directions of a two-way link."""
        try:
            with open(path, encoding="utf-8") as f:
                spec = json.load(f)
        except OSError as exc:
            raise LinkError(f"link file {path}: cannot be read ({exc.strerror or exc})") from None
        except json.JSONDecodeError as exc:
            raise LinkError(f"link file {path}: not valid JSON ({exc})") from None
        if not isinstance(spec, dict):
            raise LinkError(f"link file {path}: expected a JSON object with rate, delay, channels, edges")
        known = {"rate", "delay", "medium", "overhead", "channels", "edges"}
        unknown = sorted(set(spec) - known)
        if unknown:
            raise LinkError(f"link file {path}: unknown key(s) {', '.join(unknown)} "
                            f"(known: {', '.join(sorted(known))})")
        try:
            channels = {str(k): parse_rate(v) for k, v in dict(spec.get("channels", {})).items()}
            model = cls(rate if rate is not None else spec.get("rate", "inf"),
                        delay if delay is not None else spec.get("delay", 0.0),
                        medium if medium is not None else spec.get("medium", "unicast"),
                        overhead if overhead is not None else float(spec.get("overhead", 0.0)))
            for k, e in enumerate(spec.get("edges", [])):
                model.edges[_edge_key(e, k)] = _edge_link(e, k, model.default, channels)
        except LinkError as exc:
            raise LinkError(f"link file {path}: {exc}") from None
        return model

    def check_robots(self, robots: int) -> None:
        """Refuse per-edge values for robots the team does not have (a file written for another team)."""
        bad = sorted((i, j) for i, j in self.edges if not (0 <= i < robots and 0 <= j < robots))
        if bad:
            raise LinkError(f"the link file names edge(s) {bad} but the team has robots 0..{robots - 1}")

    def describe(self) -> dict:
        return {"rate": rate_label(self.default.rate), "rate_bit_per_s": self.default.rate,
                "delay_s": self.default.delay, "medium": self.medium, "overhead": self.overhead,
                "edges_overridden": len(self.edges)}


def _edge_key(entry: object, k: int) -> Tuple[int, int]:
    if not isinstance(entry, dict) or "src" not in entry or "dst" not in entry:
        raise LinkError(f"edge #{k}: expected an object with src and dst (robot ranks), got {entry!r}")
    src, dst = entry["src"], entry["dst"]
    if not (isinstance(src, int) and isinstance(dst, int)) or src == dst:
        raise LinkError(f"edge #{k}: src and dst must be two different robot ranks, got {src!r}, {dst!r}")
    return src, dst


def _edge_link(entry: dict, k: int, default: Link, channels: Mapping[str, float]) -> Link:
    unknown = sorted(set(entry) - {"src", "dst", "rate", "delay", "channel"})
    if unknown:
        raise LinkError(f"edge #{k}: unknown key(s) {', '.join(unknown)}")
    channel = entry.get("channel")
    if channel is not None and str(channel) not in channels:
        raise LinkError(f"edge #{k} names channel {channel!r}, which \"channels\" does not define")
    rate = (parse_rate(entry["rate"]) if "rate" in entry
            else channels[str(channel)] if channel is not None else default.rate)
    delay = parse_delay(entry["delay"]) if "delay" in entry else default.delay
    return Link(rate, delay, None if channel is None else str(channel))


class TeamClock:
    """One clock per robot, advanced once per round from what each robot sent and how long it computed."""

    def __init__(self, model: LinkModel, robots: int):
        model.check_robots(robots)
        self.model = model
        self.clocks: List[float] = [0.0] * robots

    @property
    def time(self) -> float:
        """Seconds since the start at which the slowest robot has finished its last round."""
        return max(self.clocks) if self.clocks else 0.0

    def advance(self, compute: Sequence[float], sent: Sequence[Mapping[int, int]], exchanges: int = 1) -> None:
        """One round. `compute[i]`: robot i's seconds of local work; `sent[i]`: bytes it handed to the wire
        for each neighbour this round; `exchanges`: how many sequential exchanges the round had (each
        pays the one-way delay once)."""
        n = len(self.clocks)
        if len(compute) != n or len(sent) != n:
            raise ValueError(f"TeamClock.advance needs one entry per robot ({n}); got {len(compute)} compute "
                             f"times and {len(sent)} traffic maps")
        ready = [self.clocks[i] + float(compute[i]) for i in range(n)]
        done = list(ready)                   # when each robot's own sends are out
        arrived = list(ready)                # when each robot's last incoming message is in
        free: Dict[str, float] = {}          # when each transmitter is free again
        latency = max(1, int(exchanges))
        for i in sorted(range(n), key=lambda r: (ready[r], r)):   # first ready, first on the air
            peers = [j for j in sorted(sent[i]) if sent[i][j] > 0]
            if not peers:
                continue
            if self.model.medium == "broadcast":
                links = {j: self.model.link(i, j) for j in peers}
                slowest = min(links.values(), key=lambda link: link.rate)
                channel = slowest.channel or f"robot{i}"
                start = max(ready[i], free.get(channel, 0.0))
                end = start + self.model.transfer_seconds(max(sent[i][j] for j in peers), slowest)
                free[channel] = done[i] = end
                for j in peers:
                    arrived[j] = max(arrived[j], end + latency * links[j].delay)
                continue
            t = ready[i]
            for j in peers:                  # one neighbour after another
                link = self.model.link(i, j)
                channel = link.channel or f"robot{i}"
                start = max(t, free.get(channel, 0.0))
                t = free[channel] = start + self.model.transfer_seconds(sent[i][j], link)
                arrived[j] = max(arrived[j], t + latency * link.delay)
            done[i] = t
        self.clocks = [max(done[i], arrived[i]) for i in range(n)]

    def state_dict(self) -> dict:
        return {"clocks": list(self.clocks)}

    def load_state_dict(self, state: dict) -> None:
        clocks = [float(c) for c in state["clocks"]]
        if len(clocks) != len(self.clocks):
            raise ValueError(f"the checkpoint's link clocks are for {len(clocks)} robots, this team has "
                             f"{len(self.clocks)}")
        self.clocks = clocks


def models_from_flags(rates: Optional[Sequence[object]], delay: object = None, medium: Optional[str] = None,
                      overhead: Optional[float] = None, file: Optional[str] = None) -> List[LinkModel]:
    """The runner's link models: one per rate (`--link-rate 1mbit 10mbit`: the same run priced on each
    link), all with the same delay, medium, overhead and per-edge file. No rate and no file: none."""
    if not rates and file is None:
        return []
    if file is not None:
        return [LinkModel.from_file(file, rate, delay, medium, overhead) for rate in (rates or [None])]
    return [LinkModel(rate, delay if delay is not None else 0.0, medium or "unicast",
                      overhead if overhead is not None else 0.0) for rate in (rates or [])]
