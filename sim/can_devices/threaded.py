"""What the CAN emulators share: ``process()`` over their bus, and a background thread."""

from __future__ import annotations

import threading

__all__ = ["ThreadedEmulator"]


class ThreadedEmulator:
    """Mixin for an emulator with a ``bus`` and a ``handle(msg) -> bool``.

    :meth:`process` serves the frames waiting on the bus; :meth:`start_thread` runs it until
    :meth:`stop`. An exception in the thread ends it and is raised again, chained, by
    :meth:`stop`.
    """

    _thread: threading.Thread | None = None
    _thread_error: BaseException | None = None

    def thread_name(self) -> str:
        return type(self).__name__

    def accepts(self, can_id: int) -> bool:
        """Whether a frame with this identifier may be for this device (a host with several
        devices on one bus hands each only its frames); by default every frame."""
        return True

    def process(self, timeout: float = 0.0) -> int:
        """Wait up to ``timeout`` s for a frame, then handle it and every frame already queued.

        Returns the number of frames that were this device's.
        """
        handled = 0
        msg = self.bus.recv(timeout=timeout)
        while msg is not None:
            handled += self.handle(msg)
            msg = self.bus.recv(timeout=0.0)
        return handled

    def start_thread(self):
        """Serve frames in a daemon thread until :meth:`stop`; returns ``self``."""
        if self._thread is not None:
            raise RuntimeError(f"{self.thread_name()}: the emulator thread is already running")
        self._stop_event = threading.Event()
        self._thread_error = None
        self._thread = threading.Thread(target=self._serve, name=self.thread_name(),
                                        daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        try:
            while not self._stop_event.is_set():
                self.process(timeout=0.005)
        except BaseException as exc:  # noqa: BLE001 - re-raised by stop()
            self._thread_error = exc

    def stop(self, timeout: float = 2.0) -> None:
        """Stop the thread of :meth:`start_thread` (a no-op without one).

        Raises:
            RuntimeError: the thread died of an exception (chained), or did not stop.
        """
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop_event.set()
        thread.join(timeout)
        if thread.is_alive():
            raise RuntimeError(f"{self.thread_name()}: thread did not stop")
        if self._thread_error is not None:
            error, self._thread_error = self._thread_error, None
            raise RuntimeError(f"{self.thread_name()}: thread failed") from error
