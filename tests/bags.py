"""Reading a bag back in the tests: every message of every topic, deserialised by rosbags."""

from __future__ import annotations

from pathlib import Path

from rosbags.highlevel import AnyReader


def read_messages(path: Path) -> dict[str, tuple[str, list[int], list]]:
    """topic -> (message type, the bag's receive stamps [ns], messages), for any bag AnyReader reads."""
    out: dict[str, tuple[str, list[int], list]] = {}
    with AnyReader([path]) as reader:
        for c in reader.connections:
            out[c.topic] = (c.msgtype, [], [])
        for c, stamp, raw in reader.messages():
            out[c.topic][1].append(stamp)
            out[c.topic][2].append(reader.deserialize(raw, c.msgtype))
    return out
