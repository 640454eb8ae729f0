"""CyberGlove II over its binary serial protocol, its calibration, and an emulator.

Protocol (``foamlab/hardware/PROTOCOLS.md``): the host polls with ``G``; the glove
answers ``G``, one byte per sensor (1..255), then NUL (the glove's optional timestamp
and status bytes must be off). ``S`` streams records that start with ``S`` until the
byte 0x03.
Queries are ``?`` + letter (``?S`` sensor count, ``?G`` glove status); errors are
``e`` + code (``eg``: glove not plugged in), in a record just before the NUL.

Sensor bytes are never 0, so a record is everything up to the first NUL: a record
with a 0 inside arrives short and is discarded (then polled again), and garbage
before a header byte is skipped (resynchronisation).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foamlab._util import Pacer, positive, read_json, write_json
from foamlab.lab.hardware._ports import available_ports, open_failure, port_name
from foamlab.lab.hardware._pty import PtyDevice

__all__ = ["CyberGlove", "CyberGloveEmulator", "GloveCalibration", "GloveRecord", "GloveError",
           "GloveUnplugged", "GloveTimeout", "GloveDisconnected", "SENSOR_NAMES", "CALIBRATION_POSES",
           "guided_calibration"]

#: the 22 sensors of a CyberGlove in protocol order (an 18-sensor glove has the first 18
#: minus the DIP joints; see ``sensor_names``)
SENSOR_NAMES = ("thumb_rotation", "thumb_mcp", "thumb_ip", "thumb_index_abduction",
                "index_mcp", "index_pip", "index_dip", "middle_mcp", "middle_pip", "middle_dip",
                "middle_index_abduction", "ring_mcp", "ring_pip", "ring_dip", "ring_middle_abduction",
                "pinkie_mcp", "pinkie_pip", "pinkie_dip", "pinkie_ring_abduction", "palm_arch",
                "wrist_pitch", "wrist_yaw")
_DIP = ("index_dip", "middle_dip", "ring_dip", "pinkie_dip")
ERROR_CODES = {b"?": "unknown command", b"n": "bad number", b"y": "sync input too fast",
               b"g": "glove not plugged in", b"s": "sampling rate too fast"}


def sensor_names(n_sensors: int) -> tuple:
    """Names of the sensors of an 18- or 22-sensor glove, in protocol order."""
    if n_sensors == 22:
        return SENSOR_NAMES
    if n_sensors == 18:
        return tuple(n for n in SENSOR_NAMES if n not in _DIP)
    raise ValueError(f"a CyberGlove has 18 or 22 sensors, not {n_sensors}")


class GloveError(RuntimeError):
    """The glove answered with an error code, or not in the protocol."""


class GloveUnplugged(GloveError):
    """The glove reports it is not plugged into its interface unit (``eg``)."""


class GloveTimeout(GloveError):
    """No valid record within the timeout, after the allowed retries."""


class GloveDisconnected(GloveError):
    """The serial port vanished (cable pulled, adapter unplugged). ``reconnect()``
    tries to open it again."""


# --------------------------------------------------------------------- calibration
@dataclass
class GloveCalibration:
    """Per-sensor linear calibration: angle (rad) = gain * raw + offset.

    Stored as readable JSON (``save``/``load``). ``from_two_points`` builds it from two
    (raw, angle) readings per sensor; ``fit`` from any number of them.

    Example
    -------
    >>> cal = GloveCalibration.from_two_points([10, 20], [0.0, 0.0], [110, 220], [1.0, 2.0])
    >>> cal.angles([60, 120]).round(3).tolist()
    [0.5, 1.0]
    """

    gain: np.ndarray
    offset: np.ndarray
    names: tuple = ()
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.gain = np.asarray(self.gain, float).ravel()
        self.offset = np.asarray(self.offset, float).ravel()
        if self.gain.shape != self.offset.shape or self.gain.size == 0:
            raise ValueError(f"gain and offset must be equal-length vectors, got "
                             f"{self.gain.shape} and {self.offset.shape}")
        if not (np.all(np.isfinite(self.gain)) and np.all(np.isfinite(self.offset))):
            raise ValueError("calibration gains and offsets must be finite numbers")
        if not self.names:
            n = self.gain.size
            self.names = sensor_names(n) if n in (18, 22) else tuple(f"sensor{i}" for i in range(n))
        self.names = tuple(self.names)

    @property
    def n_sensors(self) -> int:
        return self.gain.size

    @classmethod
    def identity(cls, n_sensors=22):
        """Raw bytes mapped to 0..pi (a placeholder until a real calibration)."""
        return cls(np.full(n_sensors, np.pi / 254), np.full(n_sensors, -np.pi / 254),
                   metadata={"note": "uncalibrated placeholder"})

    @classmethod
    def from_two_points(cls, raw_a, angle_a, raw_b, angle_b, **kw):
        raw_a, raw_b = np.asarray(raw_a, float), np.asarray(raw_b, float)
        angle_a, angle_b = np.asarray(angle_a, float), np.asarray(angle_b, float)
        if np.any(np.abs(raw_b - raw_a) < 1e-9):
            bad = np.nonzero(np.abs(raw_b - raw_a) < 1e-9)[0].tolist()
            raise ValueError(f"sensors {bad} read the same raw value at both calibration points; "
                             f"move those joints between the two poses")
        gain = (angle_b - angle_a) / (raw_b - raw_a)
        return cls(gain, angle_a - gain * raw_a, **kw)

    @classmethod
    def fit(cls, raw, angles, **kw):
        """Least-squares line per sensor through several (raw, angle) readings:
        ``raw`` and ``angles`` are (n_readings, n_sensors)."""
        raw, angles = np.atleast_2d(np.asarray(raw, float)), np.atleast_2d(np.asarray(angles, float))
        if raw.shape != angles.shape or raw.shape[0] < 2:
            raise ValueError(f"need at least two readings of raw and angles with equal shapes, got "
                             f"{raw.shape} and {angles.shape}")
        gain, offset = np.empty(raw.shape[1]), np.empty(raw.shape[1])
        for j in range(raw.shape[1]):
            r, a = raw[:, j], angles[:, j]
            if np.ptp(r) < 1e-9 or np.ptp(a) < 1e-12:
                raise ValueError(f"sensor {j} needs readings at two different angles with "
                                 f"different raw values (got raw {np.unique(r).tolist()})")
            gain[j], offset[j] = np.polyfit(r, a, 1)
        return cls(gain, offset, **kw)

    def angles(self, raw) -> np.ndarray:
        raw = np.asarray(raw, float)
        if raw.shape[-1] != self.n_sensors:
            raise ValueError(f"this calibration is for {self.n_sensors} sensors, got {raw.shape[-1]}")
        return self.gain * raw + self.offset

    def save(self, path) -> Path:
        return write_json(path, "foamlab-glove-calibration", {
            "units": "angle_rad = gain * raw + offset",
            "sensors": [{"name": n, "gain": float(g), "offset": float(o)}
                        for n, g, o in zip(self.names, self.gain, self.offset)],
            "metadata": self.metadata})

    @classmethod
    def load(cls, path):
        def build(doc):
            sensors = doc["sensors"]
            return cls([s["gain"] for s in sensors], [s["offset"] for s in sensors],
                       tuple(s["name"] for s in sensors), doc.get("metadata", {}))

        return read_json(path, "foamlab-glove-calibration", "glove calibration", build,
                         remedy="re-run the glove calibration (foamlab.lab.hardware.guided_calibration) "
                                "and save it again with GloveCalibration.save")


#: poses for the guided calibration: name, what to tell the operator, and the joint
#: angles (rad) the pose means for each sensor (0 where the pose leaves a joint alone)
def _pose_angles(**angles):
    return np.array([angles.get(n, 0.0) for n in SENSOR_NAMES])


CALIBRATION_POSES = (
    ("flat", "Lay the hand flat, fingers together, thumb alongside.", _pose_angles()),
    ("fist", "Make a loose fist: fingers bent at every joint, thumb across the fingers.",
     _pose_angles(thumb_rotation=1.0, thumb_mcp=0.8, thumb_ip=0.8, index_mcp=1.4, index_pip=1.5,
                  index_dip=0.9, middle_mcp=1.4, middle_pip=1.5, middle_dip=0.9, ring_mcp=1.4,
                  ring_pip=1.5, ring_dip=0.9, pinkie_mcp=1.4, pinkie_pip=1.5, pinkie_dip=0.9,
                  palm_arch=0.6)),
    ("spread", "Open the hand flat and spread the fingers as wide as you can; bend the wrist up "
               "and toward the thumb.",
     _pose_angles(thumb_index_abduction=0.9, middle_index_abduction=0.35, ring_middle_abduction=0.3,
                  pinkie_ring_abduction=0.4, wrist_pitch=0.8, wrist_yaw=0.4)),
)


def guided_calibration(glove, poses=CALIBRATION_POSES, samples=20, ready=None):
    """Calibrate a glove by posing: for each pose tell the operator what to do, wait
    for ``ready(name, instructions)`` (e.g. a notebook button, or ``input``), average
    ``samples`` records, then fit one line per sensor through all poses.

    Returns the :class:`GloveCalibration` (also set on the glove).
    """
    if not (isinstance(samples, (int, np.integer)) and samples >= 1):
        raise ValueError(f"samples must be a whole number >= 1 (records averaged per pose), got {samples!r}")
    n = glove.n_sensors
    keep = [SENSOR_NAMES.index(s) for s in sensor_names(n)]
    raws, angles = [], []
    for name, text, pose_angles in poses:
        if ready is not None:
            ready(name, text)
        raws.append(np.mean([glove.read_raw() for _ in range(samples)], axis=0))
        angles.append(np.asarray(pose_angles)[keep])
    cal = GloveCalibration.fit(raws, angles, names=sensor_names(n),
                               metadata={"poses": [p[0] for p in poses], "samples": samples,
                                         "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
    glove.calibration = cal
    return cal


# ------------------------------------------------------------------------ driver
@dataclass
class GloveRecord:
    """One glove record: host time (s, monotonic), raw sensor bytes, and angles (rad)
    if the glove is calibrated."""

    time: float
    raw: np.ndarray
    angles: np.ndarray | None = None


class CyberGlove:
    """A CyberGlove II on a serial port (a device path or any pyserial URL).

    Every read has a timeout, so nothing hangs: a record that does not come in time is
    polled again (``retries`` times) and then :class:`GloveTimeout` is raised; a bad
    record (a 0 byte inside) is discarded and polled again; ``eg`` raises
    :class:`GloveUnplugged`; a port that vanishes raises :class:`GloveDisconnected`.

    Example
    -------
    >>> from foamlab.lab.hardware import CyberGloveEmulator
    >>> with CyberGloveEmulator(n_sensors=22) as emu, CyberGlove(emu.port) as glove:
    ...     glove.n_sensors, glove.read_raw().shape
    (22, (22,))
    """

    def __init__(self, port, baudrate=115200, timeout=0.2, retries=3, calibration=None):
        try:
            baudrate, timeout, retries = int(baudrate), float(timeout), int(retries)
        except (TypeError, ValueError):
            raise ValueError(f"baudrate, timeout and retries must be numbers, got {baudrate!r}, "
                             f"{timeout!r} and {retries!r}") from None
        positive(timeout, "timeout", "seconds: every read has one, so nothing hangs")
        if retries < 0 or baudrate <= 0:
            raise ValueError(f"retries must be >= 0 and baudrate positive, got {retries} and {baudrate}")
        self.port_name, self.baudrate, self.timeout, self.retries = port_name(port), baudrate, timeout, retries
        self.calibration = calibration
        self.stats = {"records": 0, "bad_records": 0, "timeouts": 0, "resyncs": 0}
        self._serial = None
        self._open()
        try:
            try:
                self.n_sensors = self._query_sensor_count()
            except GloveTimeout:
                ports = ", ".join(available_ports()) or "none found"
                raise GloveTimeout(
                    f"nothing answered the glove's sensor-count query (?S) on {self.port_name!r} within "
                    f"{self.timeout} s ({self.retries + 1} tries): is the glove's interface unit switched "
                    f"on and connected to this port, at {self.baudrate} baud (the CyberGlove II's is "
                    f"115200)? Check the port name (serial ports here: {ports}); to work without the "
                    f"glove, use CyberGloveEmulator") from None
            if calibration is not None and calibration.n_sensors != self.n_sensors:
                raise ValueError(f"the calibration is for {calibration.n_sensors} sensors but the glove "
                                 f"has {self.n_sensors}")
        except BaseException:
            self.close()                      # the port is not left open by a failed start
            raise

    # ----------------------------------------------------------------- port
    def _open(self):
        import serial

        try:
            self._serial = serial.serial_for_url(self.port_name, baudrate=self.baudrate, bytesize=8,
                                                 parity="N", stopbits=1, timeout=self.timeout,
                                                 write_timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError, TypeError) as err:
            raise GloveDisconnected(open_failure(
                "glove", self.port_name, err, "CyberGloveEmulator (with CyberGloveEmulator() as emu: "
                "CyberGlove(emu.port))")) from None

    def reconnect(self, attempts=5, wait=0.5):
        """Reopen the port after it vanished (the cable is back in)."""
        self.close()
        for k in range(attempts):
            try:
                self._open()
                self.n_sensors = self._query_sensor_count()
                return self
            except GloveError:
                if k == attempts - 1:
                    raise
                time.sleep(wait)

    def close(self):
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:
                pass
            self._serial = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _io(self, method, *args):
        import serial
        import termios

        if self._serial is None:
            raise GloveDisconnected(f"the glove's port {self.port_name!r} is closed; call reconnect()")
        try:
            return getattr(self._serial, method)(*args)
        except (serial.SerialException, OSError, termios.error) as err:
            self.close()
            raise GloveDisconnected(f"the glove's port {self.port_name!r} vanished ({err}); "
                                    f"plug it back in and call reconnect()") from None

    def _write(self, data: bytes):
        self._io("write", data)

    def _read_until_nul(self, deadline) -> bytes | None:
        out = bytearray()
        while time.monotonic() < deadline:
            chunk = self._io("read_until", b"\x00")
            if chunk:
                out += chunk
                if out.endswith(b"\x00"):
                    return bytes(out[:-1])
        return None

    # -------------------------------------------------------------- protocol
    def _command(self, cmd: bytes, header: bytes) -> bytes:
        """Send a command; return the answer's bytes after ``header``, up to the NUL."""
        for _ in range(self.retries + 1):
            self._io("reset_input_buffer")
            self._write(cmd)
            answer = self._read_until_nul(time.monotonic() + self.timeout)
            if answer is None:
                self.stats["timeouts"] += 1
                continue
            self._raise_error(answer)
            k = answer.find(header)
            if k >= 0:
                return answer[k + len(header):]
            self.stats["resyncs"] += 1
        raise GloveTimeout(f"no answer to {cmd!r} from the glove on {self.port_name!r} within "
                           f"{self.timeout} s ({self.retries + 1} tries)")

    def _is_clean_record(self, answer: bytes, header: bytes) -> bool:
        """A record of exactly the right length: its last bytes are sensor values, even if
        they happen to read like an error pair (101, 103 is 'e', 'g')."""
        return len(answer) == self.n_sensors + 1 and answer[:1] == header

    @staticmethod
    def _raise_error(answer: bytes):
        if len(answer) >= 2 and answer[-2:-1] == b"e" and answer[-1:] in ERROR_CODES:
            code = answer[-1:]
            if code == b"g":
                raise GloveUnplugged("the glove is not plugged into its interface unit (error 'eg'); "
                                     "check the glove's connector")
            raise GloveError(f"the glove reports error 'e{code.decode()}': {ERROR_CODES[code]}")

    def _query_sensor_count(self) -> int:
        value = self._command(b"?S", b"?S")
        if len(value) != 1 or value[0] not in (18, 22):
            raise GloveError(f"the glove answered ?S with {value!r}, not a sensor count of 18 or 22")
        return int(value[0])

    def status(self) -> dict:
        """``?G``: whether the glove is initialised and plugged in."""
        value = self._command(b"?G", b"?G")
        if len(value) != 1:
            raise GloveError(f"the glove answered ?G with {value!r}")
        return {"initialized": bool(value[0] & 1), "plugged_in": bool(value[0] & 2)}

    def _parse_record(self, answer: bytes, header: bytes):
        # a record ends with its n sensor bytes, so its header sits n + 1 bytes from the
        # end (sensor bytes may equal the header's code); anything before is garbage
        k = len(answer) - self.n_sensors - 1
        if k < 0 or answer[k:k + 1] != header:
            return None                   # a 0 inside cut it short, or bytes were lost
        if k > 0:
            self.stats["resyncs"] += 1
        return np.frombuffer(answer[k + 1:], np.uint8).astype(np.int64)

    def read_raw(self) -> np.ndarray:
        """Poll one record: the raw sensor bytes as an int array (n_sensors,)."""
        for _ in range(self.retries + 1):
            self._io("reset_input_buffer")
            self._write(b"G")
            answer = self._read_until_nul(time.monotonic() + self.timeout)
            if answer is None:
                self.stats["timeouts"] += 1
                continue
            if not self._is_clean_record(answer, b"G"):
                self._raise_error(answer)
            raw = self._parse_record(answer, b"G")
            if raw is None:
                self.stats["bad_records"] += 1
                continue
            self.stats["records"] += 1
            return raw
        raise GloveTimeout(f"no valid record from the glove on {self.port_name!r} in "
                           f"{self.retries + 1} polls of {self.timeout} s (stats: {self.stats})")

    def read_angles(self) -> np.ndarray:
        """Poll one record and calibrate it: joint angles in radians."""
        if self.calibration is None:
            raise ValueError("the glove is not calibrated: set glove.calibration (GloveCalibration.load "
                             "or guided_calibration) first")
        return self.calibration.angles(self.read_raw())

    def record(self) -> GloveRecord:
        raw = self.read_raw()
        return GloveRecord(time.monotonic(), raw,
                           None if self.calibration is None else self.calibration.angles(raw))

    def stream(self, rate_hz=100.0, n=None, mode="poll"):
        """Yield :class:`GloveRecord` s at ``rate_hz`` (``n`` of them, or until the
        loop stops). ``mode="poll"`` times the polls on the host; ``mode="glove"``
        uses the glove's own streaming (``S`` ... 0x03) at its sampling rate. The
        stream is always stopped when the loop ends, also on an exception."""
        if mode not in ("poll", "glove"):
            raise ValueError(f"mode must be 'poll' or 'glove', got {mode!r}")
        if not (rate_hz is None or (np.isfinite(rate_hz) and rate_hz > 0)):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        count = 0
        if mode == "poll":
            pacer = Pacer(rate_hz)
            while n is None or count < n:
                yield self.record()
                count += 1
                pacer.wait()
            return
        self._io("reset_input_buffer")
        self._write(b"S")
        try:
            misses = 0
            while n is None or count < n:
                answer = self._read_until_nul(time.monotonic() + self.timeout)
                if answer is None:
                    misses += 1
                    self.stats["timeouts"] += 1
                    if misses > self.retries:
                        raise GloveTimeout(f"the glove stopped streaming on {self.port_name!r}")
                    continue
                if not self._is_clean_record(answer, b"S"):
                    self._raise_error(answer)
                raw = self._parse_record(answer, b"S")
                if raw is None:
                    self.stats["bad_records"] += 1
                    continue
                misses = 0
                self.stats["records"] += 1
                count += 1
                yield GloveRecord(time.monotonic(), raw,
                                  None if self.calibration is None else self.calibration.angles(raw))
        finally:
            if self._serial is not None:
                try:
                    self._serial.write(b"\x03")
                    time.sleep(0.01)
                    self._serial.reset_input_buffer()
                except Exception:
                    pass


# ---------------------------------------------------------------------- emulator
class CyberGloveEmulator(PtyDevice):
    """A virtual CyberGlove II on a pseudo-terminal (``.port`` is its device path).

    Its sensors read a synthetic hand pose: ``set_angles`` holds a pose (radians, one
    per sensor); otherwise the fingers flex and relax slowly. Raw bytes are
    ``(angle - offset) / gain`` with this glove's own hidden ``true_gain`` and
    ``true_offset`` (seeded), plus Gaussian noise of ``noise`` counts, clipped to
    1..254, so a calibration has something real to find.

    Faults for tests: ``unplug()``/``replug()`` (``eg`` errors), ``garble(n)`` (the next
    answer is preceded by ``n`` random bytes), ``bad_record()`` (the next record has a
    0 inside), ``stall(s)`` and ``vanish()`` (from :class:`PtyDevice`).
    """

    def __init__(self, n_sensors=22, noise=0.7, seed=0, stream_hz=100.0):
        super().__init__()
        self.names = sensor_names(n_sensors)
        self.n_sensors = n_sensors
        self.noise, self.stream_hz = float(noise), float(stream_hz)
        self._rng = np.random.default_rng(seed)
        # a glove of its own: about 0.6-0.9 degree per count, offsets around 40-80 counts
        self.true_gain = self._rng.uniform(0.010, 0.016, n_sensors)
        self.true_offset = -self.true_gain * self._rng.uniform(40, 80, n_sensors)
        self._angles = None
        self._t0 = time.monotonic()
        self.plugged = True
        self._garble = 0
        self._bad_next = False
        self._streaming = False
        self._next_stream = 0.0
        self.commands = []                 # the commands the host sent, decoded
        self._buf = bytearray()

    # --------------------------------------------------------------- the hand
    def set_angles(self, angles):
        """Hold a hand pose: joint angles in radians (n_sensors,); None resumes the
        built-in slow flex-and-relax motion."""
        if angles is None:
            self._angles = None
            return
        angles = np.asarray(angles, float)
        if angles.shape != (self.n_sensors,) or not np.all(np.isfinite(angles)):
            raise ValueError(f"angles must be {self.n_sensors} finite numbers (radians)")
        with self._lock:
            self._angles = angles.copy()

    def angles_now(self) -> np.ndarray:
        if self._angles is not None:
            return self._angles
        t = time.monotonic() - self._t0
        flex = 0.6 * (1 - np.cos(2 * np.pi * 0.2 * t + np.arange(self.n_sensors) * 0.3))
        return flex

    def raw_now(self) -> np.ndarray:
        counts = (self.angles_now() - self.true_offset) / self.true_gain
        counts = counts + self.noise * self._rng.standard_normal(self.n_sensors)
        return np.clip(np.rint(counts), 1, 254).astype(np.uint8)

    # ------------------------------------------------------------------ faults
    def unplug(self):
        self.plugged = False

    def replug(self):
        self.plugged = True

    def garble(self, n=7):
        self._garble = int(n)

    def bad_record(self):
        self._bad_next = True

    # ---------------------------------------------------------------- protocol
    def _reply(self, data: bytes):
        if self._garble:
            junk = self._rng.integers(1, 256, self._garble).astype(np.uint8).tobytes()
            self._garble = 0
            data = junk + data
        self.send(data)

    def _record(self, header: bytes) -> bytes:
        if not self.plugged:
            return header + b"eg\x00"
        raw = bytearray(self.raw_now().tobytes())
        if self._bad_next:
            raw[len(raw) // 2] = 0
            self._bad_next = False
        return header + bytes(raw) + b"\x00"

    def feed(self, data: bytes):
        self._buf += data
        while self._buf:
            b = self._buf[:1]
            if self._streaming:
                self._buf.clear() if b == b"\x03" else self._buf.pop(0)
                if b == b"\x03":
                    self._streaming = False
                    self.commands.append("stop")
                continue
            if b == b"G":
                self._buf.pop(0)
                self.commands.append("G")
                self._reply(self._record(b"G"))
            elif b == b"S":
                self._buf.pop(0)
                self.commands.append("S")
                self._streaming, self._next_stream = True, time.monotonic()
            elif b == b"?":
                if len(self._buf) < 2:
                    return
                what = bytes(self._buf[1:2])
                del self._buf[:2]
                self.commands.append("?" + what.decode("latin-1"))
                if what == b"S":
                    self._reply(b"?S" + bytes([self.n_sensors]) + b"\x00")
                elif what == b"G":
                    self._reply(b"?G" + bytes([1 | (2 if self.plugged else 0)]) + b"\x00")
                elif what == b"V":
                    self._reply(b"?Vfoamlab CyberGlove emulator 1.0\x00")
                else:
                    self._reply(b"e?\x00")
            else:
                self._buf.pop(0)
                self.commands.append("unknown " + b.hex())
                self._reply(b"e?\x00")

    def tick(self):
        if self._streaming and time.monotonic() >= self._next_stream:
            self._next_stream += 1.0 / self.stream_hz
            self._reply(self._record(b"S"))
