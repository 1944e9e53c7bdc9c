"""Per-cycle recording of the nodes: typed channels, streamed to MCAP and served live.

Each node declares what it records as :class:`Topic` s of :class:`Field` s (name, size, unit;
:func:`slave_topics`, :func:`master_topics`) and hands one cycle's numbers over with one call,
:meth:`Recording.add`, which only appends them to a bounded queue. A writer thread drains the
queue every ``flush_interval_s``, encodes each topic as one JSON message (a JSON Schema per
channel) and logs it through the Foxglove SDK (``foxglove-sdk``) to

- MCAP files, written while the node runs and rotated by size and/or recorded time
  (``STEM_0000.mcap``, ``STEM_0001.mcap``, ...); every message carries its ``cycle``, so a
  reader can check the files join without a gap;
- a live server speaking ``foxglove.websocket.v1`` (Foxglove, or any client of that protocol),
  with the per-cycle topics decimated to ``live_rate_hz`` (the MCAP stays complete);
- and, for the programs that read the older format, an ``.npz`` of whole-run arrays, saved at
  close (it grows with the run: no cap).

Nothing is dropped silently: if the queue is full when a cycle is handed over (the writer
cannot keep up), that cycle is dropped, counted, logged, and the count is on the
``/<side>/recording`` channel, in the MCAP's closing metadata and in :meth:`Recording.counters`
(the node's status). ``docs/recording.md`` lists the channels; ``bench/recording.py`` measures
what the hand-over costs the 1 kHz loop.

:func:`load` reads a recording (MCAP files or ``.npz``) back as one array per field, with the
run's metadata as ``meta_*`` entries, the way the demo and ``python -m sim plot`` use it.
"""

from __future__ import annotations

import collections
import glob
import json
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson

logger = logging.getLogger(__name__)

__all__ = ["Field", "Topic", "RecordingOptions", "Recording", "Recorder", "slave_topics",
           "master_topics", "load", "recording_files", "SCHEMA_PREFIX"]

SCHEMA_PREFIX = "twoport"  # schema names are twoport.<side>.<topic>
METADATA_NAME = "twoport"  # the MCAP metadata record of the run


# -- what is recorded ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Field:
    """One recorded quantity: a scalar (``size`` 0) or an array of ``size`` numbers."""

    name: str  # unique across the node's topics (it is also the .npz array's name)
    unit: str  # SI unit, or "" (counts, codes, flags)
    doc: str
    size: int = 0  # 0: a scalar; n > 0: an array of n
    kind: str = "number"  # "number" (float, null when unknown), "integer" or "boolean"

    def json_schema(self) -> dict:
        item = {"type": ["number", "null"]} if self.kind == "number" else {"type": self.kind}
        doc = f"{self.doc} ({self.unit})" if self.unit else self.doc
        if self.size:
            return {"type": "array", "items": item, "minItems": self.size,
                    "maxItems": self.size, "description": doc}
        return {**item, "description": doc}


@dataclass(frozen=True)
class Topic:
    """One channel: ``/<side>/<name>``, a message per cycle with ``t_ns``, ``cycle`` and the
    fields (``per_cycle``), or the node's status dictionary as it publishes it (not)."""

    name: str
    doc: str
    fields: tuple[Field, ...] = ()
    per_cycle: bool = True


HEADER = (Field("t_ns", "ns", "the cycle's deadline on the node's monotonic clock",
                kind="integer"),
          Field("cycle", "", "the loop's cycle index (a gap is a missed deadline: the loop "
                "skipped that cycle)", kind="integer"),
          Field("seq", "", "the recording's count of cycles handed over (consecutive: a gap "
                "is a cycle the recorder dropped, and counted)", kind="integer"))


def _f(name, unit, doc, size=0, kind="number"):
    return Field(name, unit, doc, size, kind)


def slave_topics(n: int, m: int) -> tuple[Topic, ...]:
    """The slave's channels for ``n`` joints and ``m`` task axes (``docs/recording.md``)."""
    return (
        Topic("state", "joint and task state", (
            _f("q", "rad", "joint positions", n), _f("v", "rad/s", "joint velocities", n),
            _f("x", "m", "tool position on the task axes (slave frame)", m),
            _f("xdot", "m/s", "tool velocity on the task axes", m),
            _f("x_m", "m", "the master's position in the slave frame (from its message)", m),
            _f("x_true", "m", "true tool position, world (simulator only)", 3))),
        Topic("force", "forces and the torque applied", (
            _f("F_e", "N", "measured contact force on the task axes (tared F/T)", m),
            _f("F_e_true", "N", "true force on the environment, world (simulator only)", 3),
            _f("F_cs", "N", "coupling force of the law (ramped, after the coupling's "
               "passivity controller)", m),
            _f("tau", "N m", "joint torque the actuators apply (gravity compensation "
               "excluded)", n),
            _f("ramp", "", "engagement ramp of the coupling gains, 0 to 1"))),
        Topic("energy", "energy through each port (J, cumulative net in)", (
            _f("slave_port_J", "J", "into the slave 2-port, eq. 5 (supervisor)"),
            _f("environment_J", "J", "into the environment, F_e^T x' (supervisor)"),
            _f("coupling_J", "J", "coupling observer: energy this side may still let out "
               "(the tank W)"),
            _f("coupling_port_J", "J", "net energy into the coupling 2-port at this side"),
            _f("coupling_passed_J", "J", "energy passed on to the master (sent)"),
            _f("peer_passed_J", "J", "energy the master reports passed on (null: none yet)"))),
        Topic("supervisor", "supervisor state and passivity action", (
            _f("state", "", "supervisor state: 0 idle, 1 engaged, 2 hold, 3 fault",
               kind="integer"),
            _f("torque_on", "", "the HAL is active (torque may be applied)", kind="boolean"),
            _f("passivity_active", "", "the slave-port passivity controller adds damping",
               kind="boolean"),
            _f("coupling_pc_active", "", "the coupling's passivity controller acts",
               kind="boolean"),
            _f("peer_seq", "", "seq of the newest master message (-1: none)",
               kind="integer"))),
        Topic("timing", "loop timing", (
            _f("lateness_ns", "ns", "cycle start minus its deadline", kind="integer"),
            _f("compute_ns", "ns", "cycle start to published", kind="integer"),
            _f("phase_ns", "ns", "compute phases: HAL read; kinematics, receive, supervisor "
               "and law; MBFC; HAL write; encode and publish", 5, "integer"),
            _f("rtt_ns", "ns", "round-trip time of the message taken this cycle (-1: none)",
               kind="integer"),
            _f("oneway_ns", "ns", "its one-way delay, same-host clocks only (-1: none)",
               kind="integer"),
            _f("prev_step_ns", "ns", "the previous cycle's whole step, its recording and status "
               "included (-1: none)", kind="integer"))),
        Topic("status", "the node's status message (also published on Zenoh)", per_cycle=False),
    )


def master_topics(m: int) -> tuple[Topic, ...]:
    """The master's channels for an ``m``-axis device (``docs/recording.md``)."""
    return (
        Topic("state", "device and slave state", (
            _f("x", "m", "handle position", m), _f("xdot", "m/s", "handle velocity", m),
            _f("x_s", "m", "the slave's tool position in the master frame (its message)", m))),
        Topic("force", "forces", (
            _f("F_cm", "N", "force the device applies on the handle (law, clipped)", m),
            _f("F_h_true", "N", "the operator's true force on the handle (simulator only)", m),
            _f("F_e", "N", "the slave's measured contact force (its message)", m))),
        Topic("energy", "energy through the master's port (J, cumulative)", (
            _f("coupling_J", "J", "coupling observer: energy this side may still let out "
               "(the tank W)"),
            _f("coupling_port_J", "J", "net energy into the coupling 2-port at this side"),
            _f("coupling_passed_J", "J", "energy passed on to the slave (sent)"),
            _f("peer_passed_J", "J", "energy the slave reports passed on (null: none yet)"))),
        Topic("supervisor", "coupling mode and passivity action", (
            _f("mode", "", "0 idle, 1 engaged, 2 hold, 3 fault", kind="integer"),
            _f("deadman", "", "the dead-man switch is held", kind="boolean"),
            _f("coupling_pc_active", "", "the coupling's passivity controller acts",
               kind="boolean"),
            _f("peer_seq", "", "seq of the newest slave message (-1: none)", kind="integer"))),
        Topic("timing", "loop timing", (
            _f("lateness_ns", "ns", "cycle start minus its deadline", kind="integer"),
            _f("compute_ns", "ns", "cycle start to published", kind="integer"),
            _f("rtt_ns", "ns", "round-trip time of the message taken this cycle (-1: none)",
               kind="integer"),
            _f("oneway_ns", "ns", "its one-way delay, same-host clocks only (-1: none)",
               kind="integer"))),
        Topic("status", "the node's status message (also published on Zenoh)", per_cycle=False),
    )


RECORDING_TOPIC = Topic("recording", "the recorder's own counters, once a second", (
    Field("queued", "", "cycles handed over so far", kind="integer"),
    Field("written", "", "cycles encoded and written", kind="integer"),
    Field("dropped", "", "cycles dropped because the queue was full", kind="integer"),
    Field("queue_high_water", "", "most cycles waiting at once", kind="integer"),
    Field("file_index", "", "index of the MCAP file being written", kind="integer")),
    per_cycle=False)


# -- options --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RecordingOptions:
    """Where a node's recording goes (``--record``, ``--live`` and their options)."""

    path: str | None = None  # .mcap (streamed) or .npz (saved at close); None: no file
    rotate_bytes: int | None = None  # start a new MCAP file past this size (bytes)
    rotate_s: float | None = None  # ... or after this much recorded time (s)
    live_port: int | None = None  # serve foxglove.websocket.v1 here (0: any free port)
    live_host: str = "127.0.0.1"  # the live server's address (loopback by default)
    live_rate_hz: float = 100.0  # per-cycle topics on the live server at most this often (Hz)
    queue_cycles: int = 20000  # cycles the queue holds before a cycle is dropped
    flush_interval_s: float = 0.01  # how often the writer thread drains the queue (s)
    log_time_offset_ns: int = 0  # added to t_ns for the messages' log time (epoch alignment)

    def __post_init__(self):
        if self.path is not None and Path(self.path).suffix not in (".mcap", ".npz"):
            raise ValueError(f"recording {self.path!r}: the file must end in .mcap or .npz")
        if (self.rotate_bytes or self.rotate_s) and (
                self.path is None or not self.path.endswith(".mcap")):
            raise ValueError("rotation needs an .mcap recording")
        for name in ("rotate_bytes", "rotate_s"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if self.live_port is not None and not 0 <= self.live_port <= 65535:
            raise ValueError(f"live port {self.live_port} is not a TCP port")
        if self.live_rate_hz <= 0 or self.queue_cycles < 1 or self.flush_interval_s <= 0:
            raise ValueError("live_rate_hz, queue_cycles and flush_interval_s must be > 0")

    @property
    def enabled(self) -> bool:
        return self.path is not None or self.live_port is not None


def recording_files(path: str | Path) -> list[Path]:
    """The files of one recording: ``path`` itself, or its rotated ``STEM_NNNN.mcap`` files
    in order."""
    path = Path(path)
    if path.exists():
        return [path]
    pattern = glob.escape(str(path.with_suffix(""))) + "_[0-9][0-9][0-9][0-9].mcap"
    files = sorted(Path(p) for p in glob.glob(pattern))
    if not files:
        raise FileNotFoundError(f"no recording at {path} (nor rotated files {pattern})")
    return files


# -- encoding --------------------------------------------------------------------------------------
JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY  # NaN and infinities are written as null


def _json_bytes(message: dict) -> bytes:
    """A message as JSON (orjson: numpy arrays and scalars as numbers, non-finite as null)."""
    return orjson.dumps(message, option=JSON_OPTIONS)


def _finite_or_none(value):
    """A status dictionary with non-finite floats as None (for JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, np.generic):
        return _finite_or_none(value.item())
    if isinstance(value, np.ndarray):
        return _finite_or_none(value.tolist())
    return value


def _fill(message: dict, values: dict, fields: list[tuple[str, int]]) -> None:
    """Put each field of ``values`` into ``message``: numpy arrays as they are (serialized by
    orjson), a scalar given for an array field as that many copies (NaN: unknown)."""
    for name, size in fields:
        value = values[name]
        if size:
            if type(value) is np.ndarray:
                if value.shape != (size,):
                    raise ValueError(f"{name}: shape {value.shape}, expected ({size},)")
                if not value.flags.c_contiguous:
                    value = np.ascontiguousarray(value)
            elif isinstance(value, (list, tuple)):
                if len(value) != size:
                    raise ValueError(f"{name}: {len(value)} values, expected {size}")
            else:
                value = [float(value)] * size
        message[name] = value


def _schema(side: str, topic: Topic) -> dict:
    title = f"{SCHEMA_PREFIX}.{side}.{topic.name}"
    if not topic.per_cycle:
        props = {f.name: f.json_schema() for f in topic.fields}
        return {"type": "object", "title": title, "description": topic.doc, "properties": props}
    fields = (*HEADER, *topic.fields)
    return {"type": "object", "title": title, "description": topic.doc,
            "properties": {f.name: f.json_schema() for f in fields},
            "required": [f.name for f in fields]}


# -- the .npz sink ---------------------------------------------------------------------------------
@dataclass
class Recorder:
    """Per-sample arrays of fixed shapes, grown in blocks of ``capacity`` rows (never capped);
    saved as ``.npz`` (one array per field, ``meta_*`` for metadata)."""

    capacity: int
    fields: dict[str, tuple[int, ...]]
    _blocks: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        self.n = 0
        self._grow()

    def _grow(self) -> None:
        self.data = {name: np.full((self.capacity, *shape), np.nan)
                     for name, shape in self.fields.items()}
        self._blocks.append(self.data)
        self._i = 0

    def add(self, **values) -> None:
        if self._i >= self.capacity:
            self._grow()
        i = self._i
        data = self.data
        for name, value in values.items():
            data[name][i] = value
        self._i += 1
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        full = self._blocks[:-1]
        return {name: np.concatenate([b[name] for b in full] + [self.data[name][: self._i]])
                for name in self.fields}

    def save(self, path: str, **meta) -> None:
        arrays = self.arrays()
        for key, value in meta.items():
            arrays[f"meta_{key}"] = np.asarray(value)
        np.savez(path, **arrays)


# -- the recording ---------------------------------------------------------------------------------
class Recording:
    """A node's recording (module docstring): :meth:`add` once per cycle, on the loop's thread;
    the files and the live server are written on a writer thread.

    Args:
        side: "slave" or "master" (the topics are ``/<side>/<topic>``).
        topics: what the node records (:func:`slave_topics`, :func:`master_topics`).
        options: where it goes.
        period_s: the loop period (decimation of the live stream).
        metadata: strings written at the start of each MCAP file (robot, law, ...).
    """

    CHUNK_BYTES = 262_144  # MCAP chunk (uncompressed): on disk within ~0.3 s at 1 kHz
    STATUS_QUEUE = 1000  # status messages waiting at most (50 s at 20 Hz)

    def __init__(self, side: str, topics: tuple[Topic, ...], options: RecordingOptions,
                 period_s: float, metadata: dict[str, str] | None = None):
        names = [f.name for t in topics for f in t.fields]
        if len(set(names)) != len(names) or {f.name for f in HEADER} & set(names):
            raise ValueError("field names must be unique across topics and not a header's")
        self.side, self.options, self.period_s = side, options, period_s
        self.topics = topics
        self._metadata = dict(metadata or {})  # as given, for the .npz
        self.metadata = {k: str(v) for k, v in self._metadata.items()}  # MCAP: strings
        self._cycle_topics = [t for t in topics if t.per_cycle]
        self._encoders = [(t, [(f.name, f.size) for f in t.fields]) for t in self._cycle_topics]
        self._queue: collections.deque = collections.deque()
        self._status: collections.deque = collections.deque()
        self.status_dropped = 0
        self.queued = self.written = self.dropped = self.high_water = 0
        self._reported_dropped = 0
        self._live_every = max(1, round(1.0 / (options.live_rate_hz * period_s)))
        self.file_index = -1
        self.files: list[Path] = []
        self.error = ""
        self._failed = False
        self._in_flight = False  # a cycle taken from the queue and not yet written
        self._mcap_context = self._live_context = None
        self._writer = self._server = None
        self._channels: dict[str, tuple] = {}  # topic -> (mcap channel, live channel)
        self._base_channels: dict[str, tuple] = {}
        self._npz: Recorder | None = None
        self._last_report_ns = None
        path = options.path
        if path is not None and path.endswith(".npz"):
            shapes = {f.name: () for f in HEADER}
            for t in self._cycle_topics:
                shapes.update({f.name: (f.size,) if f.size else () for f in t.fields})
            self._npz = Recorder(max(1000, round(60.0 / period_s)), shapes)
        try:
            self._open_sdk()
        except BaseException:  # e.g. the live port is taken: leave no half-open file
            if self._writer is not None:
                self._writer.close()
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{side}-recording",
                                        daemon=True)
        self._thread.start()

    # -- on the loop's thread ---------------------------------------------------------------------
    def add(self, **values) -> None:
        """Hand one cycle over (its ``t_ns``, ``cycle`` and every field of the topics).

        The values are read later, on the writer thread: pass scalars or arrays nobody changes
        afterwards (a copy of one its owner updates in place). A full queue drops the cycle and
        counts it (:attr:`dropped`)."""
        queue = self._queue
        seq = self.queued + self.dropped
        if self._failed or len(queue) >= self.options.queue_cycles:
            self.dropped += 1
            return
        values["seq"] = seq
        queue.append(values)
        self.queued += 1

    def add_status(self, t_ns: int, status: dict) -> None:
        """The node's status dictionary, as published (a fresh dict each time); counted, not
        queued, when the writer is that far behind."""
        if self._failed or len(self._status) >= self.STATUS_QUEUE:
            self.status_dropped += 1
            return
        self._status.append((t_ns, status))

    def counters(self) -> dict:
        """For the node's status: what was handed over, written and dropped."""
        return {"queued": self.queued, "written": self.written, "dropped": self.dropped,
                "status_dropped": self.status_dropped, "queue_high_water": self.high_water,
                "files": len(self.files), "live_port": self.live_port, "error": self.error}

    @property
    def live_port(self) -> int | None:
        return None if self._server is None else self._server.port

    def close(self, **meta) -> None:
        """Stop the writer thread after it has written everything queued; finish the files
        (``meta`` goes into the MCAP's closing metadata record and the ``.npz``)."""
        self._stop.set()
        self._thread.join()
        if not self._failed:
            try:
                self._drain()  # whatever came after the thread's last pass
            except Exception as exc:  # noqa: BLE001 - finish the files all the same
                self._fail(exc)
        if self.dropped:
            logger.warning("recording: %d cycles dropped in all (the writer fell behind)",
                           self.dropped)
        final = {**meta, "cycles_queued": self.queued, "cycles_written": self.written,
                 "cycles_dropped": self.dropped, "status_dropped": self.status_dropped}
        self._report(force=True)
        if self._writer is not None:
            self._writer.write_metadata(METADATA_NAME, {
                **self.metadata, **{k: str(v) for k, v in final.items()}})
            self._writer.close()
            self._writer = None
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._npz is not None:
            self._npz.save(self.options.path, **self._metadata, **final)

    # -- the writer thread ------------------------------------------------------------------------
    def _open_sdk(self) -> None:
        o = self.options
        mcap = o.path is not None and o.path.endswith(".mcap")
        if not (mcap or o.live_port is not None):
            return
        import foxglove

        topics = [*self.topics, RECORDING_TOPIC]
        if mcap:
            self._mcap_context = foxglove.Context()
        if o.live_port is not None:
            self._live_context = foxglove.Context()
        for t in topics:
            schema = _schema(self.side, t)
            name = f"/{self.side}/{t.name}"
            self._channels[t.name] = tuple(
                None if ctx is None else foxglove.Channel(name, schema=schema, context=ctx)
                for ctx in (self._mcap_context, self._live_context))
        # the SDK's channel objects without their Python wrapper (bytes in: one call less)
        self._base_channels = {name: tuple(None if c is None else c.base for c in pair)
                               for name, pair in self._channels.items()}
        if mcap:
            self._rotate(None)
        if o.live_port is not None:
            self._server = foxglove.start_server(
                name=f"twoport {self.side}", host=o.live_host, port=o.live_port,
                context=self._live_context)
            logger.info("live view: foxglove.websocket.v1 on ws://%s:%d", o.live_host,
                        self._server.port)

    def _rotate(self, t_ns: int | None) -> None:
        import foxglove

        if self._writer is not None:
            self._writer.write_metadata(f"{METADATA_NAME}.next", {
                "next_file": self._file_name(self.file_index + 1).name})
            self._writer.close()
        self.file_index += 1
        path = self._file_name(self.file_index)
        self._writer = foxglove.open_mcap(path, allow_overwrite=True,
                                          context=self._mcap_context,
                                          writer_options=self._write_options())
        self._writer.write_metadata(f"{METADATA_NAME}.start", {
            **self.metadata, "side": self.side, "file_index": str(self.file_index)})
        self.files.append(path)
        self._file_t0_ns = t_ns
        self._file_checked = 0
        if self.file_index:
            logger.info("recording: now writing %s", path)

    def _write_options(self):
        """Zstd chunks of ``CHUNK_BYTES`` (uncompressed), smaller when rotating by a size that
        would hold only a few of them, so a file's size follows what was logged."""
        from foxglove.mcap import MCAPWriteOptions

        chunk = self.CHUNK_BYTES
        if self.options.rotate_bytes:
            chunk = max(16_384, min(chunk, self.options.rotate_bytes // 2))
        return MCAPWriteOptions(chunk_size=chunk, compression_threads=0)

    def _file_name(self, index: int) -> Path:
        o = self.options
        path = Path(o.path)
        if not (o.rotate_bytes or o.rotate_s):
            return path
        return path.with_name(f"{path.stem}_{index:04d}.mcap")

    def _rotation_due(self, t_ns: int) -> bool:
        o = self.options
        if self._file_t0_ns is None:
            self._file_t0_ns = t_ns
        if o.rotate_s and t_ns - self._file_t0_ns >= o.rotate_s * 1e9:
            return True
        if o.rotate_bytes:
            self._file_checked += 1
            if self._file_checked >= 100:  # a stat every 100 cycles
                self._file_checked = 0
                try:
                    return os.path.getsize(self.files[-1]) >= o.rotate_bytes
                except OSError:
                    return False
        return False

    def _run(self) -> None:
        while not self._stop.wait(self.options.flush_interval_s):
            try:
                self._drain()
                self._report()
            except Exception as exc:  # noqa: BLE001 - the recorder must never stop the node
                self._fail(exc)
                return

    def _fail(self, exc: Exception) -> None:
        """The writer cannot go on: every cycle from now on is dropped and counted."""
        self.error = f"{type(exc).__name__}: {exc}"
        logger.error("recording failed (%s); cycles from now on are dropped (counted)",
                     self.error, exc_info=exc)
        self._failed = True
        self.dropped += len(self._queue) + self._in_flight  # the cycle it failed on too
        self._in_flight = False
        self._queue.clear()

    def _drain(self) -> None:
        queue, status = self._queue, self._status
        self.high_water = max(self.high_water, len(queue))
        offset = self.options.log_time_offset_ns
        rotating = self._writer is not None and (self.options.rotate_bytes
                                                 or self.options.rotate_s)
        while queue:
            values = queue.popleft()
            self._in_flight = True
            t_ns, cycle, seq = int(values["t_ns"]), int(values["cycle"]), values["seq"]
            if self._npz is not None:
                self._npz.add(**values)
            if self._channels:
                if rotating and self._rotation_due(t_ns):
                    self._rotate(t_ns)
                live = self._live_context is not None and cycle % self._live_every == 0
                log_time = t_ns + offset
                for topic, fields in self._encoders:
                    message = {"t_ns": t_ns, "cycle": cycle, "seq": seq}
                    _fill(message, values, fields)
                    data = orjson.dumps(message, option=JSON_OPTIONS)
                    mcap_channel, live_channel = self._base_channels[topic.name]
                    if mcap_channel is not None:
                        mcap_channel.log(data, log_time)
                    if live:
                        live_channel.log(data, log_time)
            self.written += 1
            self._in_flight = False
        while status:
            t_ns, st = status.popleft()
            if self._channels:
                self._log_both("status", _json_bytes(_finite_or_none(st)), t_ns + offset)
        if self.dropped > self._reported_dropped:
            logger.warning("recording: %d cycles dropped so far (queue of %d full)",
                           self.dropped, self.options.queue_cycles)
            self._reported_dropped = self.dropped
            self._report(force=True)

    def _log_both(self, topic: str, data: bytes, log_time: int) -> None:
        for channel in self._channels[topic]:
            if channel is not None:
                channel.log(data, log_time=log_time)

    def _report(self, force: bool = False) -> None:
        now = time.monotonic_ns()
        if not self._channels or (not force and self._last_report_ns is not None
                                  and now - self._last_report_ns < 1e9):
            return
        self._last_report_ns = now
        c = self.counters()
        message = {"queued": c["queued"], "written": c["written"], "dropped": c["dropped"],
                   "queue_high_water": c["queue_high_water"],
                   "file_index": max(0, self.file_index)}
        self._log_both("recording", _json_bytes(message),
                       time.time_ns() if self.options.log_time_offset_ns else now)


# -- reading back ----------------------------------------------------------------------------------
def load(path: str | Path) -> dict[str, np.ndarray]:
    """A recording as one array per field (rows in ``seq`` order) plus ``meta_*`` entries: an
    ``.npz`` as saved, or the MCAP file(s) of :func:`recording_files` (read with the ``mcap``
    package), with each cycle's message log time as ``log_time_ns``. Without a closing
    metadata record (a node killed), ``meta_status`` is its last status message (JSON text)."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return dict(data)
    rows: dict[str, dict[int, dict]] = collections.defaultdict(dict)
    log_times: dict[int, int] = {}
    meta: dict[str, str] = {}
    side = None
    status = None
    for file in recording_files(path):
        for channel_topic, log_time, data in _messages(file, meta):
            side, topic = channel_topic.strip("/").rsplit("/", 1)
            body = json.loads(data)
            if topic == "status":
                status = data.decode()
            elif topic != "recording":
                rows[topic][body["seq"]] = body
                log_times.setdefault(body["seq"], log_time)
    out: dict[str, np.ndarray] = {}
    # the cycles every topic has (all of them, unless a file was cut in the middle of one)
    seqs = sorted(set.intersection(*(set(r) for r in rows.values()))) if rows else []
    for topic_rows in rows.values():
        keys = next(iter(topic_rows.values())).keys()
        for key in keys:
            if key in out:  # the header, from the first topic
                continue
            values = [topic_rows[q][key] for q in seqs]
            array = np.array(values)
            if array.dtype == object:  # nulls: values the node did not know
                array = np.array(values, dtype=float)
            out[key] = array
    out["log_time_ns"] = np.array([log_times[q] for q in seqs], dtype=np.int64)
    if side is not None:
        meta.setdefault("side", side)
    for key, value in meta.items():  # numbers as numbers, as an .npz holds them
        try:
            out[f"meta_{key}"] = np.asarray(float(value))
        except ValueError:
            out[f"meta_{key}"] = np.asarray(value)
    if status is not None and "meta_status" not in out:
        out["meta_status"] = np.asarray(status)
    return out


def _merge_metadata(meta: dict, record) -> None:
    """The closing record's keys win; a file's start record fills in what is missing."""
    if record.name == METADATA_NAME:
        meta.update(record.metadata)
    elif record.name == f"{METADATA_NAME}.start":
        for key, value in record.metadata.items():
            if key != "file_index":
                meta.setdefault(key, value)


def _messages(file: Path, meta: dict):
    """(topic, log time, data) of each message of one MCAP file, its run metadata into
    ``meta``. A file cut short (a node killed before it could finish it) is read up to the cut,
    with a warning."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    with file.open("rb") as fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
        except McapError:
            summary = None
        if summary is not None:
            for _, channel, message in reader.iter_messages(log_time_order=False):
                yield channel.topic, message.log_time, message.data
            for record in reader.iter_metadata():
                _merge_metadata(meta, record)
            return
        fh.seek(0)
        channels: dict[int, str] = {}
        count = 0
        try:
            for record in StreamReader(fh, emit_chunks=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    count += 1
                    yield channels[record.channel_id], record.log_time, record.data
                elif isinstance(record, Metadata):
                    _merge_metadata(meta, record)
        except (McapError, EOFError) as exc:
            logger.warning("%s is cut short (%s): read %d messages up to the cut", file,
                           type(exc).__name__, count)


# -- command line ----------------------------------------------------------------------------------
LIVE_DEFAULT_PORT = 8765  # Foxglove's usual WebSocket port


def _port(text: str) -> int:
    import argparse

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port {port} is not in 0..65535")
    return port


def add_arguments(parser) -> None:
    """``--record``, its rotation, and ``--live`` (``docs/recording.md``)."""
    from common import cli

    group = parser.add_argument_group("recording and live view (docs/recording.md)")
    group.add_argument("--record", metavar="FILE",
                       help="record every cycle: FILE.mcap streams typed channels while running "
                       "(Foxglove MCAP); FILE.npz keeps whole-run arrays, saved at exit")
    group.add_argument("--record-rotate-mb", type=cli.positive, metavar="MB",
                       help="start a new MCAP file (FILE_0000.mcap, FILE_0001.mcap, ...) "
                       "past MB megabytes")
    group.add_argument("--record-rotate-s", type=cli.positive, metavar="S",
                       help="start a new MCAP file after S seconds of recording")
    group.add_argument("--live", type=_port, nargs="?", const=LIVE_DEFAULT_PORT, metavar="PORT",
                       help="serve the channels live over foxglove.websocket.v1 (open "
                       f"ws://HOST:PORT in Foxglove; default port {LIVE_DEFAULT_PORT}, 0: any)")
    group.add_argument("--live-host", default="127.0.0.1", metavar="HOST",
                       help="address of the live server (default: %(default)s, loopback only)")
    group.add_argument("--live-rate", type=cli.positive, default=100.0, metavar="HZ",
                       help="per-cycle channels on the live server at most HZ times a second "
                       "(default: %(default)s; the MCAP keeps every cycle)")


def options_from_args(args) -> RecordingOptions:
    """The :class:`RecordingOptions` of parsed :func:`add_arguments` options.

    Raises:
        ValueError: an inconsistent combination (e.g. rotation of an ``.npz``).
    """
    mb = getattr(args, "record_rotate_mb", None)
    options = RecordingOptions(
        path=args.record, rotate_bytes=None if mb is None else round(mb * 1e6),
        rotate_s=getattr(args, "record_rotate_s", None), live_port=getattr(args, "live", None),
        live_host=getattr(args, "live_host", "127.0.0.1"),
        live_rate_hz=getattr(args, "live_rate", 100.0),
        log_time_offset_ns=time.time_ns() - time.monotonic_ns())
    if options.live_port is not None and options.live_host not in ("127.0.0.1", "localhost",
                                                                   "::1"):
        logger.warning("live server on %s: reachable from other hosts, unauthenticated",
                       options.live_host)
    return options
