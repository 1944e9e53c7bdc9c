"""What the command lines share: argument types, and a rate limit on repeated log lines.

The argument types are ``argparse`` ``type=`` callables. Each takes the argument's text and
returns its value, or raises ``argparse.ArgumentTypeError`` with a message that quotes the text
and says what is accepted; ``argparse`` then prints it with the option's name and exits 2,
without a traceback.

:class:`RepeatedLineFilter` keeps a flood of one log line (``decoupled: ...`` 20 times a
second on a loaded machine) from burying the rest: :func:`rate_limit_logging` puts it on the
root logger's handlers.

:func:`add_realtime_arguments` gives the nodes and the device emulators the same real-time
options, and :func:`realtime_arguments_error` the same checks of them.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import re
import threading

__all__ = ["finite_float", "positive", "non_negative", "probability", "float_list",
           "RepeatedLineFilter", "rate_limit_logging"]

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d*)?(?:e[-+]?\d+)?")


class RepeatedLineFilter(logging.Filter):
    """At most ``burst`` log lines of one kind per ``window_s``; the rest are counted.

    Lines are of one kind when they come from the same logger at the same level and read the
    same once their numbers are taken out (``decoupled: no fresh slave message for 21 ms`` and
    ``... for 35 ms`` are one kind). The first line of a kind after some were suppressed says
    how many, and :meth:`flush` logs what is still counted (at the end of a run). Times are the
    records' own (``LogRecord.created``), so the filter is tested without a clock.

    Args:
        burst: lines of a kind let through per window.
        window_s: the window (s), which starts with the first line of a kind let through.
    """

    def __init__(self, burst: int = 10, window_s: float = 10.0):
        super().__init__()
        if burst < 1 or not window_s > 0:
            raise ValueError("burst must be >= 1 and window_s > 0")
        self.burst, self.window_s = burst, window_s
        self._lock = threading.Lock()
        self._kinds: dict[tuple, list] = {}  # kind -> [window start, passed, suppressed, last]

    @staticmethod
    def _kind(record: logging.LogRecord) -> tuple:
        return record.name, record.levelno, _NUMBER.sub("#", record.getMessage())

    def filter(self, record: logging.LogRecord) -> bool:
        kind = self._kind(record)
        with self._lock:
            entry = self._kinds.get(kind)
            if entry is None or record.created - entry[0] >= self.window_s:
                suppressed = entry[2] if entry is not None else 0
                self._kinds[kind] = [record.created, 1, 0, None]
                if suppressed:
                    record.msg = (f"{record.getMessage()} ({suppressed} more like this in the "
                                  f"last {self.window_s:g} s not shown)")
                    record.args = None
                return True
            if entry[1] < self.burst:
                entry[1] += 1
                return True
            entry[2] += 1
            entry[3] = record
            return False

    def flush(self, logger: logging.Logger | None = None) -> None:
        """Log, once, each kind with suppressed lines: the last of them and how many."""
        with self._lock:
            pending = [(e[2], e[3]) for e in self._kinds.values() if e[2]]
            for entry in self._kinds.values():
                entry[2] = 0
        target = logger or logging.getLogger(__name__)
        for count, record in pending:
            target.log(record.levelno, "%s (the last of %d more like it not shown)",
                       record.getMessage(), count)


def rate_limit_logging(burst: int = 10, window_s: float = 10.0) -> RepeatedLineFilter:
    """Put one :class:`RepeatedLineFilter` on every handler of the root logger (call after
    ``logging.basicConfig``) and return it."""
    line_filter = RepeatedLineFilter(burst, window_s)
    for handler in logging.getLogger().handlers:
        handler.addFilter(line_filter)
    return line_filter


def finite_float(text: str) -> float:
    """A finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def positive(text: str) -> float:
    """A finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def probability(text: str) -> float:
    """A probability below 1, in [0, 1)."""
    value = finite_float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1), got {text!r}")
    return value


def float_list(text: str) -> list[float]:
    """A comma-separated, non-empty list of finite numbers >= 0 (e.g. ``0,5,20``)."""
    items = [item.strip() for item in text.split(",")]
    if not all(items):
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}")
    try:
        return [non_negative(item) for item in items]
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"in {text!r}: {exc}") from None


def add_realtime_arguments(parser: argparse.ArgumentParser, *, io_cpu: bool = False) -> None:
    """``--realtime-priority``, ``--cpu`` and ``--lock-memory`` (and, for a node, ``--io-cpu``),
    applied by ``common.rtloop.configure_realtime``; check them with
    :func:`realtime_arguments_error`."""
    parser.add_argument("--realtime-priority", type=int, metavar="N",
                        help="SCHED_FIFO priority of every thread of the process"
                        + (", Zenoh's included" if io_cpu else "")
                        + " (needs CAP_SYS_NICE; warns and goes on without)")
    parser.add_argument("--cpu", type=int, action="append", metavar="N",
                        help="pin the process to this CPU (repeatable)" if not io_cpu else
                        "pin the process (the loop and Zenoh's threads) to this CPU "
                        "(repeatable)")
    if io_cpu:
        parser.add_argument("--io-cpu", type=int, action="append", metavar="N",
                            help="with --cpu: Zenoh's threads (and the process's others) on "
                            "this CPU instead, the loop alone on --cpu (repeatable)")
    parser.add_argument("--lock-memory", action="store_true", help="mlockall (needs privilege)")


def realtime_arguments_error(args: argparse.Namespace) -> str | None:
    """What is wrong with the real-time options (``None``: nothing): a priority outside
    SCHED_FIFO's range, a CPU this process may not run on, ``--io-cpu`` without ``--cpu``.
    Settings that are valid but not permitted here (no CAP_SYS_NICE) are left to
    ``common.rtloop.configure_realtime``, which warns and goes on without them."""
    priority = args.realtime_priority
    if priority is not None and hasattr(os, "sched_get_priority_min"):
        low = os.sched_get_priority_min(os.SCHED_FIFO)
        high = os.sched_get_priority_max(os.SCHED_FIFO)
        if not low <= priority <= high:
            return (f"--realtime-priority must be a SCHED_FIFO priority in {low}..{high}, got "
                    f"{priority}")
    io_cpus = getattr(args, "io_cpu", None)
    if io_cpus and not args.cpu:
        return "--io-cpu needs --cpu (the loop's CPU)"
    if hasattr(os, "sched_getaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        for option, cpus in (("--cpu", args.cpu), ("--io-cpu", io_cpus)):
            wrong = [cpu for cpu in cpus or () if cpu not in allowed]
            if wrong:
                return (f"{option} {wrong[0]}: not a CPU this process may run on (it may use "
                        f"{', '.join(map(str, allowed))})")
    return None
