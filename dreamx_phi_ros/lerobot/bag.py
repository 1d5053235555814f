"""Reading rosbag2 recordings (MCAP or sqlite3, zstd-compressed too) with ``rosbags``.

Every low-level failure (missing metadata, truncated chunk, bad CDR) becomes a ``BagError`` that
names the bag, here at the file boundary.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from dreamx_phi_ros.lerobot.errors import BagError
from dreamx_phi_ros.lerobot.topics import StreamConfig

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def listed_topics(path: Path) -> dict[str, int] | None:
    """{topic: message count} from the bag's metadata.yaml alone (a quick look, 100x faster than
    opening the bag); None when there is no such file or it does not parse (then open the bag)."""
    try:
        text = (Path(path) / "metadata.yaml").read_text(encoding="utf-8")
        info = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        entries = info["rosbag2_bagfile_information"]["topics_with_message_count"]
        return {str(e["topic_metadata"]["name"]): int(e["message_count"]) for e in entries}
    except (OSError, yaml.YAMLError, KeyError, TypeError, ValueError):
        return None


def custom_data(path: Path) -> dict[str, str]:
    """The ``custom_data`` of the bag's ``metadata.yaml`` (the simulator's ``dreamx.seed``,
    ``dreamx.task``, ...); {} where it has none or cannot be read."""
    try:
        text = (Path(path) / "metadata.yaml").read_text(encoding="utf-8")
        info = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
        custom = info["rosbag2_bagfile_information"].get("custom_data") or {}
        return {str(k): str(v) for k, v in custom.items()}
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return {}


def is_candidate_set(path: Path) -> bool:
    """Whether the bag's ``metadata.yaml`` marks it as a simulator candidate set
    (``custom_data`` ``dreamx.kind: candidates``, ``dreamx-phi sim candidates``)."""
    return custom_data(path).get("dreamx.kind") == "candidates"


def bags_inside(path: Path) -> list[str]:
    """The names of the bags (sub-folders with a ``metadata.yaml``) in a folder that is not a bag
    itself; [] for a bag, a file or a folder without bags. Says "a folder of bags, not a bag"
    where opening it would only say that its metadata is missing."""
    path = Path(path)
    if not path.is_dir() or (path / "metadata.yaml").exists():
        return []
    try:
        return sorted(p.name for p in path.iterdir() if (p / "metadata.yaml").is_file())
    except OSError:
        return []


def folder_of_bags(path: Path, names: list[str]) -> str:
    """``path is a folder of N bags (a, b, c, ...), not a bag`` for :func:`bags_inside`'s names."""
    shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
    return f"{path} is a folder of {len(names)} bag(s) ({shown}), not a bag"


class Bag:
    """An open rosbag2 recording; use as a context manager."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f"{self.path}: no such bag")
        inside = bags_inside(self.path)
        if inside:
            raise BagError(f"{folder_of_bags(self.path, inside)}: pass the bags themselves, "
                           f"e.g. {self.path}/*/")
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as error:  # rosbags raises several types; all mean "unreadable"
            raise BagError(
                f"{self.path}: not a readable rosbag2 recording (truncated or corrupt?): {error}"
            ) from None
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in self._reader.connections}
        self._connections = {c.topic: c for c in self._reader.connections}
        self.message_count = int(self._reader.message_count)
        if self.message_count == 0:
            self.close()
            raise BagError(f"{self.path}: the bag is empty (no messages)")

    def close(self) -> None:
        """Close the underlying reader."""
        self._reader.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def count(self, topic: str) -> int:
        """Messages recorded on ``topic``."""
        return int(self._connections[topic].msgcount)

    def resolve(self, stream: StreamConfig, feature: str, *, required: bool | None = None) -> str | None:
        """The first of the stream's candidate topics that the bag has messages on; None when the
        stream is optional and absent; a ``BagError`` listing the bag's topics otherwise."""
        for topic in stream.topics:
            if topic in self.topics and self.count(topic) > 0:
                return topic
        if not (stream.required if required is None else required):
            return None
        wanted = ", ".join(stream.topics)
        close = sorted({m for t in stream.topics for m in difflib.get_close_matches(t, self.topics, 3, 0.8)})
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        empty = [t for t in stream.topics if t in self.topics]
        what = "has no messages on it" if empty else "does not have it"
        raise BagError(
            f"{self.path}: {feature} needs topic {wanted}, but the bag {what}{hint}. "
            f"The bag has: {', '.join(sorted(self.topics)) or 'no topics'}. "
            "Fix the topic names with --config topics.yaml."
        )

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, bytes]]:
        """(topic, receive time ns, raw CDR bytes) in receive-time order."""
        connections = [self._connections[t] for t in topics]
        try:
            for connection, timestamp, rawdata in self._reader.messages(connections=connections):
                yield connection.topic, int(timestamp), rawdata
        except BagError:
            raise
        except Exception as error:
            raise BagError(
                f"{self.path}: reading messages failed (truncated or corrupt bag?): {error}"
            ) from None

    def deserialize(self, rawdata: bytes, topic: str, index: int | None = None) -> Any:
        """A raw message of ``topic`` (the ``index``-th on it, named in an error) -> message
        object (fields as in rclpy)."""
        try:
            return _TYPESTORE.deserialize_cdr(rawdata, self.topics[topic])
        except Exception as error:
            which = "a message" if index is None else f"message {index}"
            raise BagError(
                f"{self.path}: {which} on {topic} ({self.topics[topic]}) does not deserialise "
                f"(corrupt data?): {error}"
            ) from None
