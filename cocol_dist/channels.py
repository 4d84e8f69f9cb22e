"""Message channels: every stream of messages between ranks has a name, registered here.

A channel keeps one kind of traffic apart from every other on the same process group (an optimizer's
algorithm messages, its monitoring `gather`, a shared world's actions). The gloo tags of a channel are
``id · SLOTS + slot`` (slot 0 the hello, 1..63 the kinds of message), so messages of two channels can
never be mistaken for each other.

Ids are handed out in registration order, which is the same on every rank when every rank builds the
same objects in the same order (one optimizer after another, as the runner does). Every message header
and every hello carries the channel's name fingerprint (crc32), so two ranks that gave the same id to
different channels stop at the first message with an error naming the channel, instead of misreading it.
"""
from __future__ import annotations

import itertools
import zlib
from collections import Counter
from dataclasses import dataclass
from typing import Dict, Union

__all__ = ["Channel", "register", "register_numbered", "as_channel", "DEFAULT", "SLOTS", "RAW_IDS_FROM"]

SLOTS = 64               # tags per channel: slot 0 the hello, slots 1..63 the kinds of message
RAW_IDS_FROM = 1_000_000  # plain integer channels (the protocol before names) live from here up
MAX_NAME = 80


@dataclass(frozen=True)
class Channel:
    """One registered stream of messages: its name, its id (the gloo tag block) and the name's fingerprint."""
    name: str
    id: int

    @property
    def fingerprint(self) -> int:
        return zlib.crc32(self.name.encode())

    def tag(self, slot: int) -> int:
        if not 0 <= slot < SLOTS:
            raise ValueError(f"channel {self.name!r}: slot must be in 0..{SLOTS - 1}, got {slot}")
        return self.id * SLOTS + slot

    def __str__(self) -> str:
        return f"{self.id} ({self.name!r})"


_ids = itertools.count()
_by_name: Dict[str, Channel] = {}
_numbered: Counter = Counter()


def register(name: str) -> Channel:
    """A new channel called `name`, with the next id of this process. A name is registered once per
    process: two channels of one name would share their tags."""
    if not isinstance(name, str) or not name.strip() or len(name) > MAX_NAME:
        raise ValueError(f"a channel name must be a non-empty string of at most {MAX_NAME} characters, "
                         f"got {name!r}")
    if name in _by_name:
        raise ValueError(f"message channel {name!r} is already registered in this process (id "
                         f"{_by_name[name].id}); give the second one another name")
    channel = Channel(name, next(_ids))
    if channel.id >= RAW_IDS_FROM:
        raise ValueError(f"more than {RAW_IDS_FROM} message channels registered in one process")
    _by_name[name] = channel
    return channel


def register_numbered(prefix: str) -> Channel:
    """`register(f"{prefix} {k}")` for the k-th channel of that prefix in this process (k from 0), for
    objects that have no name of their own, such as the optimizers: "optimizer 0", "optimizer 1", ..."""
    k = _numbered[prefix]
    _numbered[prefix] += 1
    return register(f"{prefix} {k}")


def as_channel(channel: Union[Channel, int]) -> Channel:
    """A registered channel as it is; a plain integer (the protocol before names) as the unregistered
    channel of that id, named "channel <id>". Integers must be >= RAW_IDS_FROM, above every registered id."""
    if isinstance(channel, Channel):
        return channel
    if isinstance(channel, bool) or not isinstance(channel, int) or channel < 0:
        raise ValueError(f"a channel is a cocol_dist.channels.Channel or an integer >= 0, got {channel!r}")
    if channel < RAW_IDS_FROM:
        raise ValueError(f"integer channel {channel} would share the tags of registered channels; register a "
                         f"named one with cocol_dist.channels.register(name), or use an id >= {RAW_IDS_FROM}")
    return Channel(f"channel {channel}", channel)


#: exchanges made straight on a network, outside any optimizer
DEFAULT = register("default")
