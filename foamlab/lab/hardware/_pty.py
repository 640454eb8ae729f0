"""Pseudo-terminal devices: emulators that any program can open like a serial port.

An emulator owns a pty pair. Its ``port`` is the slave's device path (``/dev/pts/N``),
which pyserial, ROBOTIS's dynamixel-sdk or any other driver opens as if it were a USB
serial adapter; a thread serves the master end. Both ends are put in raw mode: a
canonical pty would turn 0x03 (CyberGlove's stop byte) into an interrupt and drop
buffered bytes (``foamlab/hardware/PROTOCOLS.md``).
"""
from __future__ import annotations

import os
import select
import threading
import time
import tty

__all__ = ["PtyDevice"]


class PtyDevice:
    """Base class: subclasses implement ``feed(data: bytes)`` and reply with
    ``self.send(bytes)``; ``tick()`` runs about every ``tick_s`` (for streaming).

    Everything the host sent is kept in ``received`` (raw bytes, in order)."""

    tick_s = 0.002

    def __init__(self):
        self._master = self._slave = None
        self._thread = None
        self._running = threading.Event()
        self._lock = threading.Lock()
        self.received = bytearray()
        self.port = None
        self._stall_until = 0.0

    # --------------------------------------------------------------- lifecycle
    def start(self):
        """Open the pty and serve it from a background thread; returns self."""
        if self._thread is not None:
            return self
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._running.set()
        self._thread = threading.Thread(target=self._serve, name=type(self).__name__, daemon=True)
        self._thread.start()
        return self

    def stop(self):
        """Stop serving and close the pty (a driver still reading sees the port vanish)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def __del__(self):
        try:
            self.stop()
        except Exception:
            pass

    def wait_for(self, predicate, timeout: float = 2.0) -> bool:
        """Wait until ``predicate()`` holds (True) or ``timeout`` seconds pass (False).
        Commands without a reply (a Maestro target, a Dynamixel sync write) reach the
        emulator's thread a moment after the driver returns."""
        end = time.monotonic() + float(timeout)
        while not predicate():
            if time.monotonic() > end:
                return False
            time.sleep(0.002)
        return True

    # ------------------------------------------------------------------ faults
    def stall(self, seconds: float):
        """Answer nothing (and read nothing) for ``seconds``: a hung device."""
        self._stall_until = time.monotonic() + float(seconds)

    def vanish(self):
        """The cable is pulled: the device disappears mid-session."""
        self.stop()

    # ------------------------------------------------------------------ serving
    def send(self, data: bytes):
        if self._master is None:
            return
        view = memoryview(bytes(data))
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                time.sleep(0.0005)
                continue
            except OSError:
                return
            view = view[n:]

    def feed(self, data: bytes):                      # pragma: no cover - abstract
        raise NotImplementedError

    def tick(self):
        """Called between reads (streaming devices send from here)."""

    def _serve(self):
        while self._running.is_set():
            if time.monotonic() < self._stall_until:
                time.sleep(0.001)
                continue
            try:
                ready, _, _ = select.select([self._master], [], [], self.tick_s)
            except (OSError, ValueError):
                return
            if ready and time.monotonic() < self._stall_until:
                continue                      # stalled while waiting: leave it unread
            if ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
                if data:
                    with self._lock:
                        self.received += data
                        self.feed(data)
            with self._lock:
                self.tick()
