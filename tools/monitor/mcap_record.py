"""Record published ROS 2 messages into an MCAP file (the ``ros2`` profile: ros2msg schemas, CDR messages).

The messages are the bytes rclpy puts on the wire (:func:`rclpy.serialization.serialize_message`); each
type's schema is its ``.msg`` definition followed by those of every type it uses, read from the installed
message packages (``share/<pkg>/msg`` of each ament prefix), which is what Foxglove and ``mcap_ros2`` decode
them with. The file is complete once :meth:`McapRecorder.close` has written the summary; one cut short (a
kill) still holds every chunk written before it, which MCAP readers recover.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer
from rclpy.serialization import serialize_message

from onboard.errors import CoophaulError

PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
                        "uint32", "int64", "uint64", "string", "wstring"})
SEPARATOR = "=" * 80


def type_name(msg_or_type: Any) -> str:
    """``pkg/msg/Name`` of an rclpy message (instance or class)."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def _prefixes() -> list[Path]:
    """Where message packages are installed: ``AMENT_PREFIX_PATH`` (a sourced ROS 2), then this environment
    (the pip-installed ROS 2 wheels put ``share/<pkg>/msg`` under it)."""
    listed = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [*listed, Path(sys.prefix)]


def _msg_text(pkg: str, name: str) -> str:
    for prefix in _prefixes():
        path = prefix / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise FileNotFoundError(f"{pkg}/msg/{name}.msg: not found under {', '.join(map(str, _prefixes()))}")


def _field_types(text: str, pkg: str) -> list[tuple[str, str]]:
    """The non-primitive (package, name) each field of a ``.msg`` text uses, in order."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        ftype = line.split()[0]  # constants (TYPE NAME=VALUE) are of primitive types: skipped below
        base = re.sub(r"\[.*\]$", "", ftype)  # arrays: T[], T[3], T[<=3]
        base = re.sub(r"<=\d+$", "", base)  # bounded strings: string<=8
        if base in PRIMITIVES:
            continue
        dep_pkg, _, dep_name = base.rpartition("/")
        out.append((dep_pkg or pkg, dep_name))
    return out


def msg_definition(name: str) -> str:
    """The ros2msg schema text of ``pkg/msg/Name``: its definition, then every type it depends on, each once."""
    pkg, _, leaf = name.split("/")
    text = _msg_text(pkg, leaf)
    parts, seen, todo = [text.rstrip("\n")], {(pkg, leaf)}, _field_types(text, pkg)
    while todo:
        dep = todo.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        dep_text = _msg_text(*dep)
        parts += [SEPARATOR, f"MSG: {dep[0]}/{dep[1]}", dep_text.rstrip("\n")]
        todo += _field_types(dep_text, dep[0])
    return "\n".join(parts) + "\n"


class McapRecorder:
    """Writes every message handed to :meth:`write` into ``path`` (created or replaced)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = self.path.open("wb")
        except OSError as exc:
            raise CoophaulError(f"--record: cannot write {str(self.path)!r} ({exc.strerror})") from None
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="coophaul monitor")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self.messages = 0

    def _channel(self, topic: str, msg: Any) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = type_name(msg)
            sid = self._schemas.get(name)
            if sid is None:
                try:
                    schema = msg_definition(name)
                except OSError as exc:  # a message package installed without its .msg files
                    raise CoophaulError(f"--record: no schema for {name}: {exc}") from None
                sid = self._schemas[name] = self._writer.register_schema(
                    name=name, encoding="ros2msg", data=schema.encode())
            cid = self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                                          schema_id=sid)
        return cid

    def write(self, topic: str, msg: Any, t_ns: int) -> None:
        self._sequence += 1
        self._writer.add_message(self._channel(topic, msg), log_time=t_ns, data=serialize_message(msg),
                                 publish_time=t_ns, sequence=self._sequence)
        self.messages += 1

    def close(self) -> None:
        if not self._file.closed:
            self._writer.finish()
            self._file.close()
