"""MCAP recordings of the bus: every key as a channel, with its model's JSON schema.

Foxglove and the other MCAP tools open them; ``esther play`` republishes them in time order.
"""

from __future__ import annotations

import json
import queue
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mcap.reader import make_reader
from mcap.writer import Writer

from esther_shared.keys import Keys


@dataclass(frozen=True)
class Recorded:
    key: str
    payload: bytes
    log_time_s: float


class McapRecorder:
    """Writes payloads as they come; safe to call from any thread (a writer thread owns the file)."""

    def __init__(self, path: Path, keys: Keys) -> None:
        self.path = path
        self.keys = keys
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f: IO[bytes] = path.open("wb")
        self._w = Writer(self._f)
        self._w.start(profile="", library="esther")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._q: queue.Queue[Recorded | None] = queue.Queue(maxsize=100_000)
        self.count = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes, log_time_s: float) -> None:
        try:
            self._q.put_nowait(Recorded(key, bytes(payload), log_time_s))
        except queue.Full:
            self.dropped += 1

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        model = self.keys.model_for(key)
        schema_id = 0
        if model is not None:
            name = model.__name__
            schema_id = self._schemas.get(name, 0)
            if not schema_id:
                schema_id = self._w.register_schema(
                    name=f"esther.{name}", encoding="jsonschema",
                    data=json.dumps(model.model_json_schema()).encode(),
                )
                self._schemas[name] = schema_id
        ch = self._w.register_channel(topic=key, message_encoding="json", schema_id=schema_id)
        self._channels[key] = ch
        return ch

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            ns = int(item.log_time_s * 1e9)
            publish_ns = ns
            try:
                stamp = json.loads(item.payload).get("stamp")
                # MCAP times are unsigned 64-bit nanoseconds: a stamp before 1970 or past 2262 (valid
                # per schema) keeps the log time as its publish time instead of killing this thread.
                if isinstance(stamp, (int, float)) and 0.0 <= stamp < 9.2e9:
                    publish_ns = int(stamp * 1e9)
            except (ValueError, AttributeError):
                pass
            try:
                self._w.add_message(self._channel(item.key), log_time=ns, data=item.payload,
                                    publish_time=publish_ns)
            except (ValueError, OverflowError, struct.error):
                self.dropped += 1
                continue
            self.count += 1

    def close(self) -> None:
        self._q.put(None)
        self._thread.join(30.0)
        self._w.finish()
        self._f.close()


def read(path: Path) -> Iterator[Recorded]:
    """Messages of a recording in log-time order."""
    with path.open("rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            yield Recorded(channel.topic, message.data, message.log_time / 1e9)
