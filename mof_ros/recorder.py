"""Record ROS 2 topics to an MCAP file (ros2 profile, CDR), readable by mcap-ros2-support and Foxglove.

The recorder subscribes with ``raw=True``: rclpy hands over the serialized CDR bytes, which go into
the file unchanged (no deserialize/serialize round trip, so recording a 100 Hz joint-state stream
costs little). Each channel's schema is the full ``ros2msg`` definition of its type: the type's
own ``.msg`` text followed by every type it depends on, each after a separator line of 80 ``=``
and ``MSG: pkg/Type`` (the format rosbag2 writes and `mcap_ros2.decoder` parses).

`McapRecorder` is the file side (thread-safe: DDS callbacks may run on several threads);
`TopicRecorder` attaches it to a node. Episode boundaries are written as MCAP metadata records
named ``episode`` so a reader can cut the run into episodes.

Crash safety: MCAP writes messages in compressed chunks and its index (the summary) only at
`close`. A recorder that dies (SIGKILL, power) leaves a file without summary whose last chunk may
be cut. The recorder therefore ends the chunk in progress and hands it to the OS at least every
``flush_interval_s`` of wall time (default 1 s, a background thread) or every
``flush_every_messages`` messages, and after each metadata record, so a crash loses at most the
last second. `read_messages` / `read_metadata` read such a file by streaming from the start (no
seeking to a summary that is not there) and stop cleanly at the first incomplete record.
"""

from __future__ import annotations

import os
import re
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

if TYPE_CHECKING:  # pragma: no cover
    from rclpy.node import Node

_SEPARATOR = "=" * 80
_PRIMITIVES = {
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
}  # fmt: skip
#: the topics `mof sim` records by default (cameras are left out: they would dominate the file).
DEFAULT_TOPICS: dict[str, str] = {
    "/mof/action_chunk": "mof_msgs/msg/ActionChunk",
    "/mof/router_weights": "mof_msgs/msg/RouterWeights",
    "/wbc/status": "mof_msgs/msg/ControllerStatus",
    "/wbc/joint_command": "sensor_msgs/msg/JointState",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/odom": "nav_msgs/msg/Odometry",
    "/left_ee/wrench": "geometry_msgs/msg/WrenchStamped",
    "/right_ee/wrench": "geometry_msgs/msg/WrenchStamped",
}


def _split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' or 'pkg/Type' → ('pkg', 'Type')."""
    parts = type_name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f"not a ROS message type name: {type_name!r} (expected pkg/msg/Type)")


def _msg_file(package: str, name: str) -> Path:
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    try:
        share = Path(get_package_share_directory(package))
    except PackageNotFoundError:
        raise ValueError(f"message package {package!r} is not in the ament index (source scripts/env.sh)") from None
    path = share / "msg" / f"{name}.msg"
    if not path.is_file():
        raise ValueError(f"message definition {path} does not exist")
    return path


def _field_types(text: str, package: str) -> list[tuple[str, str]]:
    """Non-primitive field types of a .msg text, as (pkg, Type)."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) > 1 and "=" in tokens[1]:
            continue  # a constant (`uint8 FOO=1`): primitive by definition
        type_token = tokens[0]
        base = re.sub(r"\[.*\]$", "", type_token)
        base = re.sub(r"<=\d+$", "", base)
        if base in _PRIMITIVES:
            continue
        if base == "Header":
            out.append(("std_msgs", "Header"))
        elif "/" in base:
            out.append(_split_type(base))
        else:
            out.append((package, base))
    return out


def message_class(type_name: str) -> type:
    """The Python class of ``pkg/msg/Type`` (rosidl_runtime_py is not in the PyPI wheels)."""
    import importlib

    package, name = _split_type(type_name)
    try:
        return getattr(importlib.import_module(f"{package}.msg"), name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {type_name!r} cannot be imported (source scripts/env.sh)") from None


def message_definition(type_name: str) -> str:
    """The full ros2msg schema text of ``type_name`` (own text, then every dependency once)."""
    package, name = _split_type(type_name)
    root = _msg_file(package, name).read_text()
    seen: set[tuple[str, str]] = {(package, name)}
    parts = [root.rstrip("\n")]
    queue = _field_types(root, package)
    while queue:
        dep = queue.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        text = _msg_file(*dep).read_text()
        parts.append(f"{_SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n{text.rstrip(chr(10))}")
        queue.extend(_field_types(text, dep[0]))
    return "\n".join(parts) + "\n"


class McapRecorder:
    """An MCAP file of serialized ROS 2 messages; `write` is thread-safe; `close` finishes the file."""

    def __init__(self, path: str | os.PathLike[str], topics: Mapping[str, str], flush_interval_s: float = 1.0,
                 flush_every_messages: int = 2000) -> None:
        if not topics:
            raise ValueError("no topics to record")
        if not (0.0 < flush_interval_s <= 60.0):
            raise ValueError(f"flush_interval_s must be in (0, 60] s, got {flush_interval_s}")
        if flush_every_messages < 1:
            raise ValueError(f"flush_every_messages must be >= 1, got {flush_every_messages}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        schemas = {t: message_definition(t) for t in set(topics.values())}  # fail before creating the file
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="mof_ros.recorder")
        self._lock = threading.Lock()
        schema_ids = {
            t: self._writer.register_schema(t.replace("/msg/", "/"), SchemaEncoding.ROS2, text.encode())
            for t, text in schemas.items()
        }
        self._channels = {
            topic: self._writer.register_channel(topic, MessageEncoding.CDR, schema_ids[type_name])
            for topic, type_name in topics.items()
        }
        self.topics = dict(topics)
        self.counts = dict.fromkeys(topics, 0)
        self._closed = False
        self.flush_interval_s = float(flush_interval_s)
        self.flush_every_messages = int(flush_every_messages)
        #: messages written to the file and handed to the OS (what survives a crash of this process).
        self.flushed_count = 0
        self._pending = 0
        self._flush_now()
        self._stop_flusher = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="mcap-flush", daemon=True)
        self._flusher.start()

    def _flush_now(self) -> None:
        """End the chunk in progress and write it to the OS (caller holds the lock or owns the file)."""
        self._writer.flush()
        self.flushed_count += self._pending
        self._pending = 0

    def _flush_loop(self) -> None:
        while not self._stop_flusher.wait(self.flush_interval_s):
            with self._lock:
                if self._closed:
                    return
                if self._pending:
                    self._flush_now()

    def flush(self) -> None:
        """Write every message so far to the OS now (a later crash of this process keeps them)."""
        with self._lock:
            if not self._closed:
                self._flush_now()

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one serialized (CDR) message of ``topic``; ignored after `close`."""
        channel = self._channels.get(topic)
        if channel is None:
            raise ValueError(f"topic {topic!r} is not recorded; recorded: {sorted(self._channels)}")
        with self._lock:
            if self._closed:
                return
            self._writer.add_message(
                channel_id=channel, log_time=int(log_time_ns),
                publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                data=bytes(data), sequence=self.counts[topic],
            )
            self.counts[topic] += 1
            self._pending += 1
            if self._pending >= self.flush_every_messages:
                self._flush_now()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record (e.g. ``episode``: index, start/end ns, success)."""
        with self._lock:
            if not self._closed:
                self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})
                self._flush_now()  # an episode boundary is worth a chunk boundary

    def close(self) -> None:
        self._stop_flusher.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()
            self.flushed_count += self._pending
            self._pending = 0
        if self._flusher is not threading.current_thread():
            self._flusher.join(timeout=5.0)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TopicRecorder:
    """Subscribes ``node`` to every topic of ``recorder`` (raw CDR) and writes what arrives.

    The log time is the wall clock at reception (as rosbag2 records), which never goes back; the
    publish time is the node's clock (sim time under ``use_sim_time``), which a sim reset
    rewinds, so episodes are cut by log time and ordered within an episode by stamps.
    """

    def __init__(self, node: Node, recorder: McapRecorder, qos_depth: int = 50) -> None:
        self.node = node
        self.recorder = recorder
        self._subs = []
        for topic, type_name in recorder.topics.items():
            msg_type = message_class(type_name)
            self._subs.append(
                node.create_subscription(msg_type, topic, self._callback(topic), qos_depth, raw=True)
            )

    def _callback(self, topic: str) -> Callable[[bytes], None]:
        def write(data: bytes) -> None:
            self.recorder.write(topic, data, time.time_ns(), self.node.get_clock().now().nanoseconds)

        return write

    def destroy(self) -> None:
        for sub in self._subs:
            self.node.destroy_subscription(sub)
        self._subs.clear()


_MAGIC = b"\x89MCAP0\r\n"


def is_complete(path: str | os.PathLike[str]) -> bool:
    """Whether the file ends with MCAP's closing magic, i.e. its writer ran `close` (summary present)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(_MAGIC):
            return False
        f.seek(-len(_MAGIC), os.SEEK_END)
        return f.read() == _MAGIC


def _stream_records(path: str | os.PathLike[str]) -> Iterator[object]:
    """Every record of an MCAP file from the start, chunks unpacked; stops at a truncated tail.

    For a file whose writer died: a record whose length runs past the end of the file, or whose
    bytes end early, is the cut; what precedes it is complete and is returned.
    """
    import struct

    from mcap.exceptions import EndOfFile, McapError, RecordLengthLimitExceeded
    from mcap.stream_reader import StreamReader
    from zstandard import ZstdError

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        records = StreamReader(f, record_size_limit=size).records
        complete_up_to = 0  # file offset after the last record read whole
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except (EndOfFile, RecordLengthLimitExceeded, McapError, ValueError, struct.error, ZstdError) as exc:
                # a record cut short reads fewer bytes than its fields or its zstd frame need
                cut = f"; bytes {complete_up_to}..{size} are an incomplete record ({type(exc).__name__}), dropped" \
                    if complete_up_to < size else ""
                warnings.warn(f"{path}: recording was not closed (no summary: its recorder died?){cut}",
                              stacklevel=3)
                return
            complete_up_to = f.tell()
            yield record


def read_messages(path: str | os.PathLike[str], topics: list[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """Yield (topic, log_time_ns, decoded message) from an MCAP file written by `McapRecorder`.

    A closed file is read through its index in log-time order; a file whose recorder died (no
    summary) is streamed in file (arrival) order up to its last complete chunk.
    """
    if is_complete(path):
        yield from _read_indexed_messages(path, topics)
        return
    from mcap.records import Channel, Message, Schema
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for record in _stream_records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels[record.channel_id]
            if topics is not None and channel.topic not in topics:
                continue
            decode = factory.decoder_for(channel.message_encoding, schemas.get(channel.schema_id))
            if decode is None:
                raise ValueError(f"{path}: channel {channel.topic!r} is not CDR with a ros2msg schema")
            yield channel.topic, record.log_time, decode(record.data)


def _read_indexed_messages(path: str | os.PathLike[str], topics: list[str] | None) -> Iterator[tuple[str, int, Any]]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
            yield channel.topic, message.log_time, decoded


def read_metadata(path: str | os.PathLike[str], name: str) -> list[dict[str, str]]:
    """Every metadata record called ``name``, in file order (also from a file whose recorder died)."""
    from mcap.reader import make_reader
    from mcap.records import Metadata

    if not is_complete(path):
        return [dict(r.metadata) for r in _stream_records(path) if isinstance(r, Metadata) and r.name == name]

    with open(path, "rb") as f:
        reader = make_reader(f)
        return [dict(m.metadata) for m in reader.iter_metadata() if m.name == name]
