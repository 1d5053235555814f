"""Atomic rosbag2 writing with ``rosbags`` (MCAP by default, sqlite3 on request).

The bag is written into a hidden temporary folder next to the target and renamed into place when
it is complete; on any error the temporary folder is removed, so no half-written bag survives.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from types import TracebackType
from typing import Any

from dreamx_phi_ros.sim.config import Storage
from dreamx_phi_ros.sim.errors import SimError
from dreamx_phi_ros.sim.messages import typestore

LATCHED_TOPICS = ("/instruction", "/candidates/index")
"""Topics recorded as offered transient local, depth 1 (the live simulator latches the
instruction): ``ros2 bag play`` replays them so, and a late subscriber still gets them."""


def offered_qos(topic: str) -> list[Any]:
    """The QoS a topic is recorded as offered with (``ros2 bag play`` publishes with it; a bag
    that records none is played reliable and volatile, which a transient-local subscriber such
    as the predictor's instruction does not match)."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    forever = QosTime(sec=9223372036, nsec=854775807)  # rmw's infinite duration, as Jazzy writes
    latched = topic in LATCHED_TOPICS
    return [Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 10,
                reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                deadline=forever, lifespan=forever, liveliness=QosLiveliness.AUTOMATIC,
                liveliness_lease_duration=forever, avoid_ros_namespace_conventions=False)]


class BagWriter:
    """``with BagWriter(path, storage) as bag: bag.write(topic, type, stamp_ns, msg)``."""

    def __init__(self, path: Path | str, storage: Storage = "mcap",
                 metadata: dict[str, str] | None = None, *, compress: bool = True) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise SimError(f"{self.path} exists already; choose a new output path or delete it")
        if not self.path.parent.is_dir():
            raise SimError(f"the folder {self.path.parent} of the output bag does not exist")
        self.storage = storage
        self.metadata = dict(metadata or {})
        self.compress = compress and storage == "mcap"
        # rosbags names the storage file after the bag folder, so the bag is built under its
        # final name inside a temporary parent folder.
        self._tmp = self.path.parent / f".{self.path.name}.partial-{os.getpid()}"
        self._inner = self._tmp / self.path.name
        self._writer: Any = None
        self._connections: dict[str, Any] = {}
        self.messages = 0

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        try:
            if self._tmp.exists():
                shutil.rmtree(self._tmp)
            self._tmp.mkdir()
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(self._inner, version=9, storage_plugin=plugin)
            if self.compress:  # zstd-compressed MCAP chunks, what `ros2 bag record` does too
                self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
            self._writer.open()
        except Exception as error:  # rosbags and the file system raise unrelated types
            shutil.rmtree(self._tmp, ignore_errors=True)
            raise SimError(f"cannot start the bag {self.path}: {error}") from error
        return self

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: Any) -> None:
        """Serialise ``msg`` (rosbags flavour) on ``topic`` at log time ``stamp_ns``."""
        if not topic.startswith("/"):
            topic = f"/{topic}"
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                                     offered_qos_profiles=offered_qos(topic))
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise SimError(f"topic {topic} carries {connection.msgtype}; cannot add {msgtype}")
        try:
            raw = typestore().serialize_cdr(msg, msgtype)
        except (AttributeError, TypeError, ValueError, KeyError) as error:
            raise SimError(f"topic {topic}: the message is not a valid {msgtype} ({error!r})"
                           ) from error
        self._writer.write(connection, stamp_ns, raw)
        self.messages += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is not None:
            self._writer.abort()
            shutil.rmtree(self._tmp, ignore_errors=True)
            return
        try:
            for key, value in sorted(self.metadata.items()):
                self._writer.set_custom_data(key, str(value))
            self._writer.close()
            os.replace(self._inner, self.path)
        except Exception as error:  # rosbags and the file system raise unrelated types
            with contextlib.suppress(Exception):
                self._writer.abort()
            raise SimError(f"cannot finish the bag {self.path}: {error}") from error
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)


def write_json_atomic(path: Path, data: object) -> None:
    """Write ``data`` as sorted, indented JSON via a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
