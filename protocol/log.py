"""The run log: a crash-safe MCAP file of exact wire payloads (agent, base station, replay).

Format: MCAP (https://mcap.dev), chunked, uncompressed. One channel per topic; a topic
is the Zenoh key expression a message travelled on, or ``local/...`` for records that
never went on the mesh (emulator drops, core inputs/outputs). Channels have
``message_encoding = "msgpack"`` and no schema (schema id 0, self-describing). Payloads
are byte-for-byte the wire payloads of :func:`protocol.codec.encode`; ``local/...``
topics may also carry a plain msgpack map of the writer's own layout.

Crash safety: the writer closes the current chunk, flushes it to the OS and fsyncs it
at least every ``flush_interval`` seconds (a background thread does it even when idle),
so a SIGKILL or a power cut loses at most that much and leaves a valid prefix. A clean
close writes the summary and footer (indexed file). :func:`read_log` reads
sequentially and stops quietly at a truncated tail or missing footer. A full or failing
disk never raises out of :meth:`LogWriter.write`: it is counted (``lost``, ``errors``)
and the writer continues in a new segment when the disk accepts writes again; a log
may be rotated into segments (``a1.mcap``, ``a1.001.mcap``, ...) that the readers follow.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.exceptions import McapError
from mcap.records import Channel, Footer
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from . import _check
from .codec import SCHEMA_VERSION, decode, encode
from .errors import MessageError
from .messages import Message

MESSAGE_ENCODING = "msgpack"
#: Largest record the reader loads (a corrupt length field must not allocate GiBs).
_RECORD_LIMIT = 256 * 1024 * 1024


@dataclass(frozen=True)
class LogRecord:
    """One logged message. ``message`` is set when the payload decodes as a protocol
    message; otherwise ``data`` holds the plain msgpack value (``local/...`` records)
    if it parses, and ``error`` says why it is not a protocol message."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes
    message: Message | None
    data: Any = None
    error: str | None = None


class LogWriter:
    """Append-only MCAP writer; use as a context manager. Thread-safe. Never kills its
    process over the disk.

    ``write(topic, payload, log_time_ns=None)``: ``payload`` is a protocol Message (encoded
    here), the exact ``bytes`` received or sent, or (for ``local/...`` topics) a plain
    dict/list packed as msgpack. ``metadata`` (str -> str) is stored in an MCAP
    metadata record named ``pfleet`` (in every segment).

    Disk faults: a failed write, flush or fsync (``ENOSPC``, ``EFBIG`` under
    ``RLIMIT_FSIZE``, ``EIO``) is counted (``errors``), the records not yet on disk
    are counted as ``lost`` and the writer goes *failed*: later records are counted as
    lost, not raised, and every ``retry_s`` it tries to continue in a new segment.
    ``status`` says what happened (None while all is well). Opening the first file
    still raises OSError: the caller decides whether to run without a log
    (:class:`protocol.shell.Process` does, and says so).

    Durability: every ``flush_interval`` s the chunk in progress is written and, with
    ``fsync`` (the default), fsynced, so a power cut loses at most that window.

    Rotation: with ``rotate_bytes`` and/or ``rotate_s`` the writer closes the current
    file (complete, indexed) and continues in ``<stem>.001.mcap``, ``<stem>.002.mcap``,
    ...; :func:`read_log` and :func:`scan_log` given the first file read them all. This
    also bounds the in-memory MCAP index (one entry per chunk) to one segment. With
    ``append`` an existing log is never overwritten: the writer starts in the next
    free segment (a restarted process's log continues where the last one ended).
    """

    def __init__(self, path: str | os.PathLike, flush_interval: float = 0.5,
                 metadata: dict[str, str] | None = None, fsync: bool = True,
                 chunk_size: int = 256 * 1024, rotate_bytes: int | None = None,
                 rotate_s: float | None = None, retry_s: float = 1.0,
                 append: bool = False) -> None:
        if not flush_interval > 0:
            raise ValueError("flush_interval must be > 0")
        if rotate_bytes is not None and rotate_bytes < 4096:
            raise ValueError("rotate_bytes must be >= 4096")
        if rotate_s is not None and not rotate_s > 0:
            raise ValueError("rotate_s must be > 0")
        self.path = Path(path)
        self.flush_interval = float(flush_interval)
        self._fsync = fsync
        self._chunk_size = chunk_size
        self._rotate_bytes = rotate_bytes
        self._rotate_s = rotate_s
        self._retry_s = float(retry_s)
        self._meta = {"schema_version": str(SCHEMA_VERSION),
                      "created_unix_ns": str(time.time_ns())}
        self._meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
        self._lock = threading.Lock()
        self._closed = False
        self.count = 0  # records accepted by write()
        self.lost = 0  # records known not to have reached the disk
        self.errors = 0  # failed writes / flushes / fsyncs
        self.segments = 0  # files started
        self._first = 0  # index of this writer's first segment
        if append:  # a restarted process continues its log in the next free segment
            while segment_path(self.path, self._first).exists():
                self._first += 1
        self._error = ""
        self._file: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._next_retry = 0.0
        self._open_segment(self.segment_path(self._first))  # OSError: no log at all
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._flusher, name="pfleet-log-flush",
                                        daemon=True)
        self._thread.start()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ segments
    def segment_path(self, index: int) -> Path:
        """The file of segment ``index`` (0: ``path`` itself)."""
        return segment_path(self.path, index)

    def _open_segment(self, path: Path) -> None:
        f: IO[bytes] = open(path, "wb")  # noqa: SIM115 (closed in _close_segment)
        try:
            # no per-chunk message indexes: they cost ~12 MB of RAM per hour of log
            # (a 0.5 s flush = 7,200 chunks/h x ~20 channels); readers need the chunk
            # indexes only (the summary still lists every chunk and channel)
            w = Writer(f, chunk_size=self._chunk_size, compression=CompressionType.NONE,
                       index_types=IndexType.ALL & ~IndexType.MESSAGE)
            w.start(profile="", library="pfleet protocol.log")
            w.add_metadata("pfleet", {**self._meta, "segment": str(self.segments)})
            self._file, self._writer = f, w
            self._channels: dict[str, int] = {}
            self._seq: dict[int, int] = {}
            self._dirty = False
            self._unflushed = 0
            self._good_offset = 0
            self._opened = time.monotonic()
            self._flush()
        except BaseException:
            self._file = self._writer = None
            with contextlib.suppress(OSError):
                f.close()
            raise
        self.segments += 1

    def _close_segment(self, finish: bool, sync: bool = True) -> None:
        f, w, self._file, self._writer = self._file, self._writer, None, None
        if f is None:
            return
        try:
            if finish and w is not None:
                w.finish()
                f.flush()
                if self._fsync and sync:
                    os.fsync(f.fileno())
        except OSError as e:
            self._failed(e)
        finally:
            with contextlib.suppress(OSError):
                f.close()

    def _failed(self, e: OSError) -> None:
        """The disk refused: count, drop the segment, retry later in a new one.

        Records since the last good flush are lost unless a chunk of them reached the
        file whole (the writer finalises chunks by size too): those are re-counted from
        the file, so ``count - lost`` is what a reader finds."""
        self.errors += 1
        name = self._file.name if self._file is not None else None
        if self._file is not None:
            self._close_segment(finish=False)  # (close() may still push buffered bytes)
        on_disk = _count_from(name, self._good_offset) if self._unflushed and name else 0
        self.lost += max(0, self._unflushed - on_disk)
        self._unflushed = 0
        self._error = e.strerror or str(e)
        self._next_retry = time.monotonic() + self._retry_s

    def _retry(self) -> bool:
        if self._writer is not None:
            return True
        if time.monotonic() < self._next_retry:
            return False
        try:
            self._open_segment(self.segment_path(self._first + self.segments))
        except OSError as e:
            self.errors += 1
            self._next_retry = time.monotonic() + self._retry_s
            self._error = e.strerror or str(e)
            return False
        return True

    def _maybe_rotate(self) -> None:
        assert self._file is not None
        size_due = self._rotate_bytes is not None and self._file.tell() >= self._rotate_bytes
        time_due = self._rotate_s is not None and \
            time.monotonic() - self._opened >= self._rotate_s
        if size_due or time_due:
            self._close_segment(finish=True)
            self._next_retry = 0.0
            self._retry()

    # ------------------------------------------------------------------ writing
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            assert self._writer is not None
            cid = self._writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=0,
                metadata={"pfleet.schema_version": str(SCHEMA_VERSION)})
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    def write(self, topic: str, payload: Message | bytes | bytearray | memoryview | dict | list,
              log_time_ns: int | None = None, publish_time_ns: int | None = None) -> None:
        """Append one record (``log_time_ns`` defaults to now, publish time to log time).

        Bad arguments raise (TypeError / ValueError); disk errors never do (see class)."""
        if not isinstance(topic, str) or not topic or len(topic) > 1024:
            raise ValueError(f"bad topic {topic!r:.80}")
        if isinstance(payload, Message):
            data = encode(payload)
        elif isinstance(payload, (bytes, bytearray, memoryview)):
            data = bytes(payload)
        elif isinstance(payload, (dict, list)):
            data = msgpack.packb(_check.plain("payload", payload), use_bin_type=True)
        else:
            raise TypeError(f"cannot log a {type(payload).__name__}")
        t = time.time_ns() if log_time_ns is None else int(log_time_ns)
        pt = t if publish_time_ns is None else int(publish_time_ns)
        with self._lock:
            if self._closed:
                raise ValueError("write to a closed LogWriter")
            self.count += 1
            if not self._retry():
                self.lost += 1
                return
            assert self._writer is not None
            try:
                cid = self._channel(topic)
                self._writer.add_message(channel_id=cid, log_time=t, data=data,
                                         publish_time=pt, sequence=self._seq[cid])
            except OSError as e:
                self._unflushed += 1
                self._failed(e)
                return
            self._seq[cid] += 1
            self._dirty = True
            self._unflushed += 1

    def _flush(self, sync: bool = True) -> None:
        assert self._writer is not None and self._file is not None
        self._writer.flush()  # closes the chunk in progress and flushes the file object
        if self._fsync and sync:
            os.fsync(self._file.fileno())
        self._dirty = False
        self._unflushed = 0
        self._good_offset = self._file.tell()

    def _flush_safe(self, sync: bool = True) -> int | None:
        """Flush (and fsync, unless ``sync`` is False); with ``sync`` False returns a
        duplicate of the file descriptor to fsync outside the lock (or None)."""
        if self._writer is None:
            self._retry()
            return None
        try:
            dirty = self._dirty
            if dirty:
                self._flush(sync)
            self._maybe_rotate()
            if dirty and not sync and self._fsync and self._file is not None:
                return os.dup(self._file.fileno())
        except OSError as e:
            self._failed(e)
        return None

    def flush(self) -> None:
        """Make everything written so far durable (against a kill; with fsync, a power cut)."""
        with self._lock:
            if not self._closed:
                self._flush_safe()

    def _flusher(self) -> None:
        while not self._stop.wait(self.flush_interval):
            fd = None
            with self._lock:
                if self._closed:
                    return
                try:
                    fd = self._flush_safe(sync=False)
                    seg = self.segments
                except Exception as e:  # the flush thread must never die
                    self.errors += 1
                    self._error = f"{type(e).__name__}: {e}"
            if fd is None:
                continue
            # fsync without the lock: a slow disk must not stall the writers (the loop)
            try:
                os.fsync(fd)
            except OSError as e:
                with self._lock:
                    if not self._closed and self.segments == seg and self._file is not None:
                        self._failed(e)
            finally:
                os.close(fd)

    @property
    def status(self) -> str | None:
        """Why the log is not recording (None while it is)."""
        if self._closed or self._writer is not None:
            return None
        return (f"log writes failing ({self._error}); {self.lost} records lost so far; "
                f"retrying every {self._retry_s:g} s")

    def counters(self) -> dict[str, int]:
        """``log.*`` counters for Health."""
        return {"log.records": self.count, "log.lost": self.lost, "log.errors": self.errors,
                "log.segments": self.segments}

    def close(self) -> None:
        """Write the summary and footer and close the file (idempotent; never raises
        over the disk)."""
        self._stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            # no fsync here: a clean close hands everything to the OS, which writes it
            # back (and syncs at shutdown); the periodic fsync bounds a power cut while
            # running, and an fsync on a busy disk could hold up the exit for seconds
            self._close_segment(finish=True, sync=False)
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=0.5)  # (it may be in an fsync; a daemon thread)


def _count_from(path: str | os.PathLike, offset: int) -> int:
    """Messages in the whole records of ``path`` after byte ``offset`` (a record boundary)."""
    n = 0
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            reader = StreamReader(f, skip_magic=True, record_size_limit=_RECORD_LIMIT)
            for rec in reader.records:
                if isinstance(rec, McapMessage):
                    n += 1
    except Exception:  # noqa: BLE001 - a truncated tail ends the count
        pass
    return n


def segment_path(path: str | os.PathLike, index: int) -> Path:
    """Segment ``index`` of the log whose first file is ``path`` (``a1.mcap``,
    ``a1.001.mcap``, ``a1.002.mcap``, ...)."""
    p = Path(path)
    return p if index == 0 else p.with_name(f"{p.stem}.{index:03d}{p.suffix}")


def segments(path: str | os.PathLike) -> list[Path]:
    """The files of a (possibly rotated) log, first to last; gaps end the list."""
    out = [Path(path)]
    i = 1
    while True:
        nxt = segment_path(path, i)
        if not nxt.exists():
            break
        out.append(nxt)
        i += 1
    return out


def _make_record(topic: str, m: McapMessage) -> LogRecord:
    data = bytes(m.data)
    try:
        return LogRecord(topic, m.log_time, m.publish_time, data, decode(data))
    except MessageError as e:
        plain: Any = None
        with contextlib.suppress(Exception):
            plain = msgpack.unpackb(data, raw=False)
        return LogRecord(topic, m.log_time, m.publish_time, data, None, plain, str(e))


@dataclass
class LogInfo:
    """Result of :func:`scan_log`."""

    count: int
    topics: dict[str, int]
    complete: bool  # footer present (clean close)
    first_ns: int | None
    last_ns: int | None


def _iter(path: str | os.PathLike, status: dict[str, Any]) -> Iterator[tuple[str, McapMessage]]:
    """Every message of every segment of the log at ``path``; a truncated or corrupt
    tail ends that segment quietly (the next segment, if any, is still read)."""
    files = segments(path)
    footers = 0
    for seg in files:
        channels: dict[int, str] = {}
        with open(seg, "rb") as f:
            reader = StreamReader(f, record_size_limit=_RECORD_LIMIT)
            try:
                for rec in reader.records:
                    if isinstance(rec, Channel):
                        channels[rec.id] = rec.topic
                    elif isinstance(rec, McapMessage):
                        topic = channels.get(rec.channel_id)
                        if topic is not None:
                            yield topic, rec
                    elif isinstance(rec, Footer):
                        footers += 1
            except (McapError, EOFError, ValueError, OSError, IndexError, KeyError,
                    struct.error, UnicodeDecodeError, OverflowError, MemoryError) as e:
                status["tail_error"] = True  # truncated/corrupt tail: keep what was read
                status["error"] = f"{type(e).__name__}: {e}"
    status["complete"] = footers == len(files)
    status["segments"] = len(files)


def read_log(path: str | os.PathLike, topics: Iterable[str] | None = None,
             decode_messages: bool = True) -> Iterator[LogRecord]:
    """Yield the records of a run log in file order; survives a truncated tail.

    ``topics``: only these topics. ``decode_messages=False`` skips decoding
    (``message`` is None, ``error`` None) for fast scans.
    """
    wanted = set(topics) if topics is not None else None
    status: dict[str, Any] = {}
    for topic, m in _iter(path, status):
        if wanted is not None and topic not in wanted:
            continue
        if decode_messages:
            yield _make_record(topic, m)
        else:
            yield LogRecord(topic, m.log_time, m.publish_time, bytes(m.data), None)


def scan_log(path: str | os.PathLike) -> LogInfo:
    """Count records per topic and tell whether the log was closed cleanly."""
    status: dict[str, Any] = {}
    topics: dict[str, int] = {}
    first = last = None
    n = 0
    for topic, m in _iter(path, status):
        n += 1
        topics[topic] = topics.get(topic, 0) + 1
        first = m.log_time if first is None else min(first, m.log_time)
        last = m.log_time if last is None else max(last, m.log_time)
    return LogInfo(n, topics, bool(status.get("complete")), first, last)


def recover(src: str | os.PathLike, dst: str | os.PathLike) -> int:
    """Rewrite a (possibly truncated) log as a complete, indexed one; returns the count."""
    n = 0
    with LogWriter(dst) as w:
        for r in read_log(src, decode_messages=False):
            w.write(r.topic, r.payload, r.log_time_ns, r.publish_time_ns)
            n += 1
    return n


def _jsonable(x: Any) -> Any:
    if isinstance(x, bytes):
        return {"base64_len": len(x)}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def to_json_mcap(src: str | os.PathLike, dst: str | os.PathLike) -> int:
    """Export a log as schemaless-JSON MCAP for Foxglove (which does not decode msgpack).

    Protocol messages become their field maps with arrays as nested lists; other
    records their plain value. Returns the number of messages written.
    """
    import numpy as np

    n = 0
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start(profile="", library="pfleet protocol.log.to_json_mcap")
        chans: dict[str, int] = {}
        for r in read_log(src):
            if r.message is not None:
                body: Any = {"type": r.message.TYPE}
                for k, v in vars(r.message).items():
                    body[k] = v.tolist() if isinstance(v, np.ndarray) else v
            else:
                body = {"raw": r.data, "error": r.error}
            if r.topic not in chans:
                chans[r.topic] = w.register_channel(r.topic, "json", 0)
            w.add_message(chans[r.topic], r.log_time_ns,
                          json.dumps(_jsonable(body)).encode(), r.publish_time_ns)
            n += 1
        w.finish()
    return n
