"""Tendon servos: one safe interface over a Pololu Maestro and over Dynamixel (2.0).

Both take normalised activations (0 = tendon slack, 1 = the maximum actuation found for
that tendon) through a :class:`TendonCalibration`, and both are built so that nothing
bad reaches a motor:

- every command is validated (shape, finite) and clamped to [0, 1], then the device
  units are clamped again to each tendon's calibrated range;
- motion is rate-limited (``max_rate`` activation units per second);
- on ``release()``, ``close()``, leaving a ``with`` block (also by an exception or
  Ctrl-C), garbage collection or interpreter exit, every tendon goes back to slack;
- bad input (NaN, wrong length, not numbers) raises ValueError *and* releases the tendons.

Bytes on the wire, timeouts and what "slack" means: ``foamlab/hardware/PROTOCOLS.md``.
"""
from __future__ import annotations

import atexit
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab._util import positive, read_json, write_json
from foamlab.lab.hardware._ports import open_failure, port_name

__all__ = ["TendonCalibration", "MaestroServos", "DynamixelServos", "ServoError",
           "MAESTRO_LIMITS", "DYNAMIXEL_LIMITS"]

#: absolute device limits: Maestro targets in quarter-microseconds (992-2000 us, the
#: Maestro's default range), Dynamixel X-series goal positions in ticks (4096 a turn)
MAESTRO_LIMITS = (3968, 8000)
DYNAMIXEL_LIMITS = (0, 4095)


class ServoError(RuntimeError):
    """The servo controller did not answer, or answered with an error."""


@dataclass
class TendonCalibration:
    """Per tendon, the device position where it is just slack and where it reaches
    its maximum actuation (in device units; either may be the larger). Activation a
    maps to ``slack + a (full - slack)``.

    Example
    -------
    >>> cal = TendonCalibration([6000, 6000], [7000, 5000], units="quarter-us")
    >>> cal.to_device([0.5, 1.0]).tolist()
    [6500, 5000]
    """

    slack: np.ndarray
    full: np.ndarray
    names: tuple = ()
    units: str = "device units"
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.slack = np.asarray(self.slack, float).ravel()
        self.full = np.asarray(self.full, float).ravel()
        if self.slack.shape != self.full.shape or self.slack.size == 0:
            raise ValueError(f"slack and full must be equal-length lists, got {self.slack.shape} "
                             f"and {self.full.shape}")
        if not (np.all(np.isfinite(self.slack)) and np.all(np.isfinite(self.full))):
            raise ValueError("tendon calibration positions must be finite numbers")
        self.names = tuple(self.names) or tuple(f"tendon{i}" for i in range(self.slack.size))
        if len(self.names) != self.slack.size:
            raise ValueError(f"{len(self.names)} names for {self.slack.size} tendons")

    @property
    def n_tendons(self) -> int:
        return self.slack.size

    @property
    def low(self):
        return np.minimum(self.slack, self.full)

    @property
    def high(self):
        return np.maximum(self.slack, self.full)

    def to_device(self, activations) -> np.ndarray:
        a = np.clip(np.asarray(activations, float), 0.0, 1.0)
        pos = np.rint(self.slack + a * (self.full - self.slack))
        return np.clip(pos, self.low, self.high).astype(np.int64)

    def save(self, path) -> Path:
        return write_json(path, "foamlab-tendon-calibration", {
            "units": self.units,
            "tendons": [{"name": n, "slack": float(s), "full": float(f)}
                        for n, s, f in zip(self.names, self.slack, self.full)],
            "metadata": self.metadata})

    @classmethod
    def load(cls, path):
        def build(doc):
            t = doc["tendons"]
            return cls([x["slack"] for x in t], [x["full"] for x in t], tuple(x["name"] for x in t),
                       doc.get("units", "device units"), doc.get("metadata", {}))

        return read_json(path, "foamlab-tendon-calibration", "tendon calibration", build,
                         remedy="re-run the tendon calibration (foamlab.lab.widgets.TendonCalibrationPanel, "
                                "or jog each servo to its slack and full positions) and save it again "
                                "with TendonCalibration.save")


_OPEN = weakref.WeakSet()


@atexit.register
def _release_all():                                    # the interpreter is exiting
    for servos in list(_OPEN):
        try:
            servos.close()
        except Exception:
            pass


class _TendonServos:
    """The safety layer shared by every backend; subclasses implement ``_send``
    (device units per tendon) and ``_close_device``."""

    limits = (0, 0)
    units = "device units"

    def __init__(self, n_tendons, calibration=None, max_rate=2.0, max_step_s=0.05):
        self.n_tendons = int(n_tendons)
        self._check_settings(self.n_tendons, calibration, max_rate)
        self.calibration = calibration
        self.max_rate, self.max_step_s = float(max_rate), float(max_step_s)
        self._last = np.zeros(self.n_tendons)      # activations last commanded
        self._last_t = None
        self.closed = False
        self.sent = []                             # (time, device targets) of every command
        _OPEN.add(self)

    @staticmethod
    def _check_settings(n_tendons, calibration, max_rate):
        """Checked by every backend before it opens its port or enables a motor."""
        if calibration is not None and not isinstance(calibration, TendonCalibration):
            raise TypeError(f"calibration must be a TendonCalibration (TendonCalibration.load(path) reads "
                             f"a saved one), got {type(calibration).__name__}")
        if calibration is not None and calibration.n_tendons != n_tendons:
            raise ValueError(f"the calibration has {calibration.n_tendons} tendons, the servos "
                             f"{n_tendons}")
        positive(max_rate, "max_rate", "activation per second")

    # --------------------------------------------------------------- commands
    def _require_calibration(self):
        if self.calibration is None:
            raise ValueError("calibrate the tendons first (TendonCalibration: slack and full "
                             "positions), e.g. with foamlab.lab.widgets.TendonCalibrationPanel, or "
                             "TendonCalibration.load a saved one")

    def _checked(self, activations) -> np.ndarray:
        try:
            a = np.asarray(activations, dtype=float)
        except (TypeError, ValueError) as err:
            self.release()
            raise ValueError(f"activations must be {self.n_tendons} numbers, got {activations!r} "
                             f"({err}); tendons released") from None
        if a.shape != (self.n_tendons,):
            self.release()
            raise ValueError(f"activations must be {self.n_tendons} numbers, got shape {a.shape}; "
                             f"tendons released")
        if not np.all(np.isfinite(a)):
            self.release()
            raise ValueError(f"activations must be finite, got {a.tolist()}; tendons released")
        return np.clip(a, 0.0, 1.0)

    def set_activations(self, activations) -> np.ndarray:
        """Command normalised activations (0 slack .. 1 full), clamped and rate-limited:
        each call moves a tendon at most ``max_rate`` x (time since the last call,
        at most ``max_step_s``). Returns the activations actually commanded.
        :meth:`move_to` ramps to a far target."""
        self._require_calibration()
        target = self._checked(activations)
        now = time.monotonic()
        dt = self.max_step_s if self._last_t is None else min(now - self._last_t, self.max_step_s)
        step = self.max_rate * max(dt, 0.0)
        a = self._last + np.clip(target - self._last, -step, step)
        self._command(a, now)
        return a.copy()

    def move_to(self, activations, rate_hz=100.0):
        """Ramp to activations at the rate limit (blocking); returns them."""
        positive(rate_hz, "rate_hz", "commands per second")
        target = self._checked(activations)
        while True:
            a = self.set_activations(target)
            if np.allclose(a, target, atol=1e-9):
                return a
            time.sleep(1.0 / rate_hz)

    def _command(self, a, now):
        dev = self.calibration.to_device(a)
        dev = np.clip(dev, self.calibration.low, self.calibration.high)
        dev = np.clip(dev, *self.limits).astype(np.int64)
        self._send(dev)
        self.sent.append((now, dev))
        del self.sent[:-1000]
        self._last, self._last_t = a, now

    def release(self):
        """Every tendon to its slack position at once (no rate limit: slack is safe)."""
        if self.closed or self.calibration is None:
            return
        slack = np.clip(np.rint(self.calibration.slack), *self.limits).astype(np.int64)
        try:
            self._send(slack)
            self.sent.append((time.monotonic(), slack))
        finally:
            self._last, self._last_t = np.zeros(self.n_tendons), time.monotonic()

    def jog(self, tendon: int, position: int):
        """Calibration only: put one tendon's servo at a raw device position (within
        the device's absolute limits); the others stay where they are."""
        if not 0 <= int(tendon) < self.n_tendons:
            raise ValueError(f"tendon must be 0..{self.n_tendons - 1}, got {tendon}")
        if not np.isfinite(position):
            raise ValueError(f"position must be a number of {self.units}, got {position!r}")
        lo, hi = self.limits
        if not lo <= position <= hi:
            raise ValueError(f"position {position} is outside the device's range {lo}..{hi} {self.units}")
        current = (self.sent[-1][1].copy() if self.sent else
                   np.full(self.n_tendons, (lo + hi) // 2, np.int64))
        current[int(tendon)] = int(position)
        self._send(current)
        self.sent.append((time.monotonic(), current))

    def close(self):
        """Release every tendon, then close the port."""
        if self.closed:
            return
        try:
            self.release()
        finally:
            self.closed = True
            _OPEN.discard(self)
            self._close_device()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def _send(self, device_targets):                   # pragma: no cover - abstract
        raise NotImplementedError

    def _close_device(self):                            # pragma: no cover - abstract
        raise NotImplementedError


# ---------------------------------------------------------------- Pololu Maestro
class MaestroServos(_TendonServos):
    """Hobby servos on a Pololu Maestro (compact protocol), one channel per tendon.

    Contiguous channels are set with one "set multiple targets" command (0x9F), others
    one "set target" (0x84) each. Targets are quarter-microseconds.

    Example
    -------
    >>> from foamlab.lab.hardware import MaestroEmulator, TendonCalibration
    >>> cal = TendonCalibration([6000] * 2, [7000] * 2)
    >>> with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[0, 1], calibration=cal) as s:
    ...     _ = s.set_activations([0.0, 0.0])
    ...     emu.wait_for(lambda: emu.targets[:2] == [6000, 6000])
    True
    """

    limits = MAESTRO_LIMITS
    units = "quarter-microseconds"

    def __init__(self, port, channels=(0, 1, 2, 3, 4, 5, 6, 7, 8, 9), calibration=None, baudrate=9600,
                 max_rate=2.0, timeout=0.2):
        import serial

        try:
            self.channels = [int(c) for c in channels]
        except (TypeError, ValueError):
            raise ValueError(f"channels must be a list of distinct channel numbers 0..23, one per "
                             f"tendon, got {channels!r}") from None
        if not self.channels or len(set(self.channels)) != len(self.channels) or \
                not all(0 <= c < 24 for c in self.channels):
            raise ValueError(f"channels must be distinct numbers 0..23, got {list(channels)}")
        self._check_settings(len(self.channels), calibration, max_rate)     # before the port opens
        port = port_name(port)
        try:
            self._serial = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout,
                                                 write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError, TypeError) as err:
            raise ServoError(open_failure("Maestro", port, err, "MaestroEmulator (with MaestroEmulator() "
                                          "as emu: MaestroServos(emu.port, ...))")) from None
        super().__init__(len(self.channels), calibration, max_rate)

    def _send(self, targets):
        chans = self.channels
        data = bytearray()
        if chans == list(range(chans[0], chans[0] + len(chans))):
            data += bytes([0x9F, len(chans), chans[0]])
            for t in targets:
                data += bytes([int(t) & 0x7F, (int(t) >> 7) & 0x7F])
        else:
            for c, t in zip(chans, targets):
                data += bytes([0x84, c, int(t) & 0x7F, (int(t) >> 7) & 0x7F])
        try:
            self._serial.write(bytes(data))
        except Exception as err:
            raise ServoError(f"the Maestro's port failed while sending ({err})") from None

    def _ask(self, request: bytes, what: str) -> int:
        """Send a request and read its two-byte little-endian answer."""
        if self.closed:
            raise ServoError(f"the Maestro's port is closed; open a new MaestroServos to {what}")
        try:
            self._serial.reset_input_buffer()
            self._serial.write(request)
            answer = self._serial.read(2)
        except Exception as err:
            raise ServoError(f"the Maestro's port failed while asking '{what}' ({err}): is it still "
                             f"plugged in?") from None
        if len(answer) != 2:
            raise ServoError(f"the Maestro did not answer '{what}' within {self._serial.timeout} s: is it "
                             f"powered, and its serial mode 'USB Dual Port' (Maestro Control Center)?")
        return answer[0] | answer[1] << 8

    def get_position(self, tendon: int) -> int:
        """The channel's current position (quarter-microseconds)."""
        if not 0 <= int(tendon) < self.n_tendons:
            raise ValueError(f"tendon must be 0..{self.n_tendons - 1}, got {tendon}")
        return self._ask(bytes([0x90, self.channels[int(tendon)]]), "get position")

    def get_errors(self) -> int:
        """The Maestro's error bits (and clears them); 0 means none."""
        return self._ask(bytes([0xA1]), "get errors")

    def _close_device(self):
        self._serial.close()


# -------------------------------------------------------------------- Dynamixel
ADDR_TORQUE_ENABLE, ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION = 64, 116, 132


class DynamixelServos(_TendonServos):
    """Dynamixel X-series servos over Protocol 2.0, through ROBOTIS's dynamixel-sdk:
    pings every ID, writes its slack goal position while torque is still off (so the horn
    does not jump when torque comes on), enables torque, and sets all goal positions with
    one sync write.
    Positions are ticks (4096 a turn). On close the tendons go slack, then torque off.

    Example
    -------
    >>> from foamlab.lab.hardware import DynamixelEmulator, TendonCalibration
    >>> cal = TendonCalibration([2048] * 2, [3048] * 2)
    >>> with DynamixelEmulator(ids=[1, 2]) as emu, DynamixelServos(emu.port, ids=[1, 2], calibration=cal) as s:
    ...     _ = s.set_activations([0.0, 0.0])
    ...     emu.wait_for(lambda: emu.goal_positions() == {1: 2048, 2: 2048})
    True
    """

    limits = DYNAMIXEL_LIMITS
    units = "ticks"

    def __init__(self, port, ids=(1, 2, 3, 4, 5, 6, 7, 8, 9, 10), calibration=None, baudrate=57600,
                 max_rate=2.0):
        from dynamixel_sdk import COMM_SUCCESS, GroupSyncWrite, PacketHandler, PortHandler

        try:
            self.ids = [int(i) for i in ids]
        except (TypeError, ValueError):
            raise ValueError(f"ids must be a list of distinct Dynamixel IDs 0..252, one per tendon, "
                             f"got {ids!r}") from None
        if not self.ids or len(set(self.ids)) != len(self.ids) or not all(0 <= i < 253 for i in self.ids):
            raise ValueError(f"ids must be distinct numbers 0..252, got {list(ids)}")
        self._check_settings(len(self.ids), calibration, max_rate)     # before any torque is on
        self._ok = COMM_SUCCESS
        port = port_name(port)
        self._port = PortHandler(str(port))
        try:
            self._port.openPort()
        except Exception as err:
            raise ServoError(open_failure("Dynamixel bus", port, err, "DynamixelEmulator (with "
                                          "DynamixelEmulator(ids=[1, 2]) as emu: DynamixelServos(emu.port, "
                                          "ids=[1, 2], ...))")) from None
        try:
            opened = self._port.setBaudRate(int(baudrate))
        except Exception as err:
            opened, why = False, f" ({err})"
        else:
            why = ""
        if not opened:
            self._port.closePort()
            raise ServoError(f"cannot set the Dynamixel bus {port!r} to {baudrate} baud{why}: use one of "
                             f"the rates the servos support (X-series leave the factory at 57600; "
                             f"9600, 115200, 1000000, 2000000, 3000000, 4000000 are others)")
        self._packet = PacketHandler(2.0)
        enabled = []
        try:
            for i in self.ids:
                _, result, error = self._packet.ping(self._port, i)
                self._check(result, error, f"ping ID {i}", hint=(
                    f": no servo answered as ID {i} at {baudrate} baud on {port!r}; check that it is "
                    f"powered and daisy-chained, and its ID and baud rate (ROBOTIS's Dynamixel Wizard "
                    f"shows them; X-series leave the factory as ID 1 at 57600 baud) against ids="
                    f"{self.ids}"))
                if calibration is not None:        # hold the tendon slack from the first instant
                    k = self.ids.index(i)
                    slack = int(np.clip(np.rint(calibration.slack[k]), *self.limits))
                    result, error = self._packet.write4ByteTxRx(self._port, i, ADDR_GOAL_POSITION, slack)
                    self._check(result, error, f"slack goal position on ID {i}")
                enabled.append(i)                  # torque may be on even if the answer is lost
                result, error = self._packet.write1ByteTxRx(self._port, i, ADDR_TORQUE_ENABLE, 1)
                self._check(result, error, f"torque enable on ID {i}")
        except BaseException:
            for i in enabled:                      # leave nothing holding a tendon
                try:
                    self._packet.write1ByteTxRx(self._port, i, ADDR_TORQUE_ENABLE, 0)
                except Exception:
                    pass
            self._port.closePort()
            raise
        self._sync = GroupSyncWrite(self._port, self._packet, ADDR_GOAL_POSITION, 4)
        super().__init__(len(self.ids), calibration, max_rate)

    def _check(self, result, error, what, hint=""):
        if result != self._ok:
            raise ServoError(f"Dynamixel {what}: {self._packet.getTxRxResult(result)}{hint}")
        if error:
            raise ServoError(f"Dynamixel {what}: {self._packet.getRxPacketError(error)}")

    def _send(self, targets):
        self._sync.clearParam()
        for i, t in zip(self.ids, targets):
            t = int(t)
            self._sync.addParam(i, [t & 0xFF, (t >> 8) & 0xFF, (t >> 16) & 0xFF, (t >> 24) & 0xFF])
        result = self._sync.txPacket()
        self._sync.clearParam()
        if result != self._ok:
            raise ServoError(f"Dynamixel sync write failed: {self._packet.getTxRxResult(result)}")

    def present_positions(self) -> dict:
        out = {}
        for i in self.ids:
            value, result, error = self._packet.read4ByteTxRx(self._port, i, ADDR_PRESENT_POSITION)
            self._check(result, error, f"read present position of ID {i}")
            out[i] = int(value)
        return out

    def _close_device(self):
        try:
            for i in self.ids:
                self._packet.write1ByteTxRx(self._port, i, ADDR_TORQUE_ENABLE, 0)
        finally:
            self._port.closePort()
