"""Servo-controller emulators on pseudo-terminals, strict about framing.

:class:`MaestroEmulator` speaks the Maestro's compact and Pololu protocols;
:class:`DynamixelEmulator` answers Dynamixel Protocol 2.0 (ROBOTIS's dynamixel-sdk can
talk to it). Both record every command they accepted (``log``) and every framing,
checksum or CRC error they saw (``errors``), so tests can assert on them.
(The CyberGlove emulator lives in :mod:`foamlab.lab.hardware.glove`.) What each emulator
accepts and answers: ``foamlab/hardware/PROTOCOLS.md``.
"""
from __future__ import annotations

import time

from foamlab.lab.hardware._pty import PtyDevice

__all__ = ["MaestroEmulator", "DynamixelEmulator", "dynamixel_crc", "CONTROL_TABLES"]

# Maestro error bits (Pololu Maestro Servo Controller User's Guide, "Errors"); bit 3 is
# the CRC error, which only CRC-enabled mode raises
SERIAL_BUFFER_FULL = 1 << 2
SERIAL_CRC_ERROR = 1 << 3
SERIAL_PROTOCOL_ERROR = 1 << 4


class MaestroEmulator(PtyDevice):
    """A virtual Pololu Maestro with ``n_channels`` channels.

    ``targets[c]`` is each channel's target in quarter-microseconds (0 = no pulses);
    ``log`` holds (time, command, channel, value) for every accepted command. A data
    byte with its top bit set where a data byte belongs is a framing error: the
    command is dropped and the serial-protocol error bit is set, as on the device.
    """

    def __init__(self, n_channels=24, device_number=12):
        super().__init__()
        self.n_channels, self.device_number = int(n_channels), int(device_number)
        self.targets = [0] * self.n_channels
        self.speeds = [0] * self.n_channels
        self.error_bits = 0
        self.log, self.errors = [], []
        self._buf = bytearray()

    def _fail(self, why):
        self.error_bits |= SERIAL_PROTOCOL_ERROR
        self.errors.append((time.monotonic(), why))

    def _need(self, n):
        return len(self._buf) >= n

    def feed(self, data: bytes):
        self._buf += data
        while self._buf:
            consumed = self._one()
            if consumed == 0:
                return
            del self._buf[:consumed]

    def _data_ok(self, start, n, what):
        bad = [b for b in self._buf[start:start + n] if b & 0x80]
        if bad:
            self._fail(f"{what}: data byte {bad[0]:#04x} has its top bit set")
            return False
        return True

    def _one(self) -> int:
        """Handle one command at the front of the buffer; bytes consumed (0: wait)."""
        buf, cmd = self._buf, self._buf[0]
        offset = 0
        if cmd == 0xAA:                                  # Pololu protocol: AA, device, cmd & 0x7F
            if not self._need(3):
                return 0
            if buf[1] != self.device_number:
                return 1 + self._skip_other_device()
            cmd, offset = buf[2] | 0x80, 2
        elif not cmd & 0x80:
            self._fail(f"byte {cmd:#04x} where a command byte was expected")
            return 1
        sizes = {0x84: 3, 0x87: 3, 0x89: 3, 0x90: 1, 0x93: 0, 0xA1: 0, 0xA2: 0}
        if cmd == 0x9F:
            if not self._need(offset + 3):
                return 0
            count, first = buf[offset + 1], buf[offset + 2]
            n = 2 + 2 * count
            if not self._need(offset + 1 + n):
                return 0
            if not self._data_ok(offset + 1, n, "set multiple targets"):
                return offset + 1 + n
            if first + count > self.n_channels:
                self._fail(f"set multiple targets: channels {first}..{first + count - 1} do not exist")
                return offset + 1 + n
            for k in range(count):
                lo, hi = buf[offset + 3 + 2 * k], buf[offset + 4 + 2 * k]
                self._set_target(first + k, lo | hi << 7)
            return offset + 1 + n
        if cmd not in sizes:
            self._fail(f"unknown command {cmd:#04x}")
            return offset + 1
        n = sizes[cmd]
        if not self._need(offset + 1 + n):
            return 0
        if not self._data_ok(offset + 1, n, f"command {cmd:#04x}"):
            return offset + 1 + n
        args = buf[offset + 1:offset + 1 + n]
        if n and args[0] >= self.n_channels:
            self._fail(f"command {cmd:#04x}: channel {args[0]} does not exist")
            return offset + 1 + n
        if cmd == 0x84:
            self._set_target(args[0], args[1] | args[2] << 7)
        elif cmd == 0x87:
            self.speeds[args[0]] = args[1] | args[2] << 7
            self.log.append((time.monotonic(), "speed", args[0], self.speeds[args[0]]))
        elif cmd == 0x89:
            self.log.append((time.monotonic(), "acceleration", args[0], args[1] | args[2] << 7))
        elif cmd == 0x90:
            t = self.targets[args[0]]
            self.send(bytes([t & 0xFF, t >> 8 & 0xFF]))
        elif cmd == 0x93:
            self.send(b"\x00")
        elif cmd == 0xA1:
            self.send(bytes([self.error_bits & 0xFF, self.error_bits >> 8 & 0xFF]))
            self.error_bits = 0
        elif cmd == 0xA2:
            self.log.append((time.monotonic(), "go home", None, None))
        return offset + 1 + n

    def _skip_other_device(self):
        # a command for another device on the same line: skip to the next command byte
        k = 1
        while k < len(self._buf) and not (self._buf[k] & 0x80):
            k += 1
        return k - 1

    def _set_target(self, channel, target):
        self.targets[channel] = target
        self.log.append((time.monotonic(), "target", channel, target))


# --------------------------------------------------------------------- Dynamixel
def dynamixel_crc(data) -> int:
    """CRC-16 of Dynamixel Protocol 2.0 (polynomial 0x8005, initial value 0).

    >>> hex(dynamixel_crc(bytes.fromhex("FFFFFD0001030001")))
    '0x4e19'
    """
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def _stuff(body: bytes) -> bytes:
    return body.replace(b"\xFF\xFF\xFD", b"\xFF\xFF\xFD\xFD")


def _unstuff(body: bytes) -> bytes:
    return body.replace(b"\xFF\xFF\xFD\xFD", b"\xFF\xFF\xFD")


HEADER = b"\xFF\xFF\xFD\x00"
PING, READ, WRITE, SYNC_READ, SYNC_WRITE, STATUS = 0x01, 0x02, 0x03, 0x82, 0x83, 0x55
BROADCAST = 0xFE
ERR_RESULT, ERR_INSTRUCTION, ERR_CRC, ERR_RANGE, ERR_LENGTH, ERR_LIMIT, ERR_ACCESS = range(1, 8)


#: Control tables of the emulated X-series models, from ROBOTIS's e-Manual ("Control Table
#: of EEPROM Area" / "of RAM Area" of the XL430-W250 and XM430-W350 pages): address ->
#: (size in bytes, name, access "R" or "RW", initial value or None). Addresses 0..63 are
#: the EEPROM area, which "can only be modified when the value of Torque Enable(64) is
#: set to '0'"; Torque Enable "= 1 ... all Data in the EEPROM area will be locked". The
#: RAM area (64 on), Goal Position (116) included, is writable with torque off or on.
_X430_COMMON = {
    0: (2, "Model Number", "R", None), 2: (4, "Model Information", "R", 0), 6: (1, "Firmware Version", "R", None),
    7: (1, "ID", "RW", None), 8: (1, "Baud Rate", "RW", 1), 9: (1, "Return Delay Time", "RW", 250),
    10: (1, "Drive Mode", "RW", 0), 11: (1, "Operating Mode", "RW", 3), 12: (1, "Secondary(Shadow) ID", "RW", 255),
    13: (1, "Protocol Type", "RW", 2), 20: (4, "Homing Offset", "RW", 0), 24: (4, "Moving Threshold", "RW", 10),
    31: (1, "Temperature Limit", "RW", None), 32: (2, "Max Voltage Limit", "RW", None),
    34: (2, "Min Voltage Limit", "RW", None), 36: (2, "PWM Limit", "RW", 885), 44: (4, "Velocity Limit", "RW", None),
    48: (4, "Max Position Limit", "RW", 4095), 52: (4, "Min Position Limit", "RW", 0),
    60: (1, "Startup Configuration", "RW", 0), 63: (1, "Shutdown", "RW", 52),
    64: (1, "Torque Enable", "RW", 0), 65: (1, "LED", "RW", 0), 68: (1, "Status Return Level", "RW", 2),
    69: (1, "Registered Instruction", "R", 0), 70: (1, "Hardware Error Status", "R", 0),
    76: (2, "Velocity I Gain", "RW", None), 78: (2, "Velocity P Gain", "RW", None),
    80: (2, "Position D Gain", "RW", None), 82: (2, "Position I Gain", "RW", 0), 84: (2, "Position P Gain", "RW", None),
    88: (2, "Feedforward 2nd Gain", "RW", 0), 90: (2, "Feedforward 1st Gain", "RW", 0), 98: (1, "Bus Watchdog", "RW", 0),
    100: (2, "Goal PWM", "RW", None), 104: (4, "Goal Velocity", "RW", None), 108: (4, "Profile Acceleration", "RW", 0),
    112: (4, "Profile Velocity", "RW", 0), 116: (4, "Goal Position", "RW", None), 120: (2, "Realtime Tick", "R", None),
    122: (1, "Moving", "R", 0), 123: (1, "Moving Status", "R", 0), 124: (2, "Present PWM", "R", None),
    126: (2, "Present Load", "R", None), 128: (4, "Present Velocity", "R", None),
    132: (4, "Present Position", "R", None), 136: (4, "Velocity Trajectory", "R", None),
    140: (4, "Position Trajectory", "R", None), 144: (2, "Present Input Voltage", "R", None),
    146: (1, "Present Temperature", "R", None), 147: (1, "Backup Ready", "R", None),
    **{168 + 2 * k: (2, f"Indirect Address {k + 1}", "RW", 224 + k) for k in range(28)},
    **{224 + k: (1, f"Indirect Data {k + 1}", "RW", 0) for k in range(28)},
}
#: model number -> (model name, control table); both keep their position items where
#: the XL430-W250 has them; the XM430-W350 adds current control
CONTROL_TABLES = {
    1060: ("XL430-W250", {**_X430_COMMON, 31: (1, "Temperature Limit", "RW", 72),
                          32: (2, "Max Voltage Limit", "RW", 140), 34: (2, "Min Voltage Limit", "RW", 60),
                          44: (4, "Velocity Limit", "RW", 265), 76: (2, "Velocity I Gain", "RW", 1000),
                          78: (2, "Velocity P Gain", "RW", 100), 80: (2, "Position D Gain", "RW", 4000),
                          84: (2, "Position P Gain", "RW", 640)}),
    1020: ("XM430-W350", {**_X430_COMMON, 31: (1, "Temperature Limit", "RW", 80),
                          32: (2, "Max Voltage Limit", "RW", 160), 34: (2, "Min Voltage Limit", "RW", 95),
                          38: (2, "Current Limit", "RW", 1193), 44: (4, "Velocity Limit", "RW", 200),
                          76: (2, "Velocity I Gain", "RW", 1920), 78: (2, "Velocity P Gain", "RW", 100),
                          80: (2, "Position D Gain", "RW", 0), 84: (2, "Position P Gain", "RW", 800),
                          102: (2, "Goal Current", "RW", None), 126: (2, "Present Current", "R", None)}),
}
EEPROM_END = 64          # addresses below this are the EEPROM area
ADDR_OPERATING_MODE, ADDR_MAX_POSITION, ADDR_MIN_POSITION = 11, 48, 52
ADDR_TORQUE_ENABLE, ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION = 64, 116, 132


class DynamixelEmulator(PtyDevice):
    """Virtual Dynamixel X-series servos (Protocol 2.0) sharing one bus.

    Each ID has the control table of its model (:data:`CONTROL_TABLES`: the XL430-W250,
    model 1060, by default, or the XM430-W350, 1020), with the e-Manual's initial
    values, and the access rules of the device: a write to a read-only item or to an
    address that is no item gets the access error (7); the EEPROM area (addresses
    0..63: ID, baud rate, operating mode, position limits, ...) is locked while Torque
    Enable (64) is 1 (access error); the RAM area is writable with torque off or on, so a
    driver may write Goal Position (116) first and then enable torque, and the horn does
    not jump. A Goal Position outside the position limits (52, 48) in position control
    mode gets the data limit error (6), and Torque Enable other than 0 or 1 the data range
    error (4). The emulated horn is at its goal at once while torque is on and stays where
    it is while torque is off (Present Position, 132). Packets with a bad CRC are
    answered with the CRC error (and logged in ``errors``); ``log`` holds (time,
    instruction, id, address, data) for every accepted instruction.
    """

    def __init__(self, ids=(1, 2, 3, 4, 5, 6, 7, 8, 9, 10), model_number=1060, firmware=46, position=0):
        super().__init__()
        if int(model_number) not in CONTROL_TABLES:
            raise ValueError(f"model_number must be one of {sorted(CONTROL_TABLES)} "
                             f"({', '.join(v[0] for v in CONTROL_TABLES.values())}), got {model_number!r}")
        self.model_number = int(model_number)
        self.model, self.items = CONTROL_TABLES[self.model_number]
        self._owner = {}                                  # address -> start address of its item
        for addr, (size, *_rest) in self.items.items():
            for k in range(size):
                self._owner[addr + k] = addr
        self.ids = [int(i) for i in ids]
        self.tables = {}
        for i in self.ids:
            t = bytearray(256)
            for addr, (size, _name, _access, initial) in self.items.items():
                if initial is not None:
                    t[addr:addr + size] = int(initial).to_bytes(size, "little", signed=initial < 0)
            t[0:2] = self.model_number.to_bytes(2, "little")
            t[6], t[7] = firmware, i
            t[116:120] = t[132:136] = int(position).to_bytes(4, "little", signed=True)
            self.tables[i] = t
        self.log, self.errors = [], []
        self._buf = bytearray()

    def goal_positions(self) -> dict:
        return {i: int.from_bytes(t[116:120], "little", signed=True) for i, t in self.tables.items()}

    def torque(self) -> dict:
        return {i: bool(t[64]) for i, t in self.tables.items()}

    def _status(self, dxl_id, error=0, params=b""):
        # the length field counts the (stuffed) bytes after it
        stuffed = _stuff(bytes([STATUS, error]) + params)
        packet = HEADER + bytes([dxl_id]) + (len(stuffed) + 2).to_bytes(2, "little") + stuffed
        self.send(packet + dynamixel_crc(packet).to_bytes(2, "little"))

    def feed(self, data: bytes):
        self._buf += data
        while True:
            k = self._buf.find(HEADER)
            if k < 0:
                if len(self._buf) > 3:
                    del self._buf[:-3]
                return
            if k:
                self.errors.append((time.monotonic(), f"{k} stray bytes before a header"))
                del self._buf[:k]
            if len(self._buf) < 7:
                return
            length = int.from_bytes(self._buf[5:7], "little")
            total = 7 + length
            if length < 3:
                self.errors.append((time.monotonic(), f"length {length} is too short"))
                del self._buf[:4]
                continue
            if len(self._buf) < total:
                return
            packet = bytes(self._buf[:total])
            del self._buf[:total]
            self._packet(packet)

    def _packet(self, packet):
        dxl_id, inst = packet[4], packet[7]
        crc = int.from_bytes(packet[-2:], "little")
        if dynamixel_crc(packet[:-2]) != crc:
            self.errors.append((time.monotonic(), f"CRC error in a packet to ID {dxl_id}"))
            if dxl_id in self.tables:
                self._status(dxl_id, ERR_CRC)
            return
        params = _unstuff(packet[8:-2])
        if inst == SYNC_WRITE:
            self._sync_write(params)
            return
        if inst == SYNC_READ:
            self._sync_read(params)
            return
        if dxl_id == BROADCAST and inst == PING:
            for i in self.ids:
                self._ping(i)
            return
        if dxl_id not in self.tables:
            return                                        # someone else's packet
        if inst == PING:
            self._ping(dxl_id)
        elif inst == READ:
            if len(params) != 4:
                self.errors.append((time.monotonic(), "READ needs 4 parameter bytes"))
                return self._status(dxl_id, ERR_LENGTH)
            addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:], "little")
            if addr + n > 256:
                return self._status(dxl_id, ERR_ACCESS)
            self.log.append((time.monotonic(), "read", dxl_id, addr, n))
            self._status(dxl_id, 0, bytes(self.tables[dxl_id][addr:addr + n]))
        elif inst == WRITE:
            if len(params) < 3:
                return self._status(dxl_id, ERR_LENGTH)
            addr, data = int.from_bytes(params[:2], "little"), params[2:]
            error = self._write(dxl_id, addr, data)
            self._status(dxl_id, error)
        else:
            self.errors.append((time.monotonic(), f"unsupported instruction {inst:#04x}"))
            self._status(dxl_id, ERR_INSTRUCTION)

    def _ping(self, dxl_id):
        t = self.tables[dxl_id]
        self.log.append((time.monotonic(), "ping", dxl_id, None, None))
        self._status(dxl_id, 0, bytes(t[0:2]) + bytes([t[6]]))

    def present_positions(self) -> dict:
        return {i: int.from_bytes(t[132:136], "little", signed=True) for i, t in self.tables.items()}

    def _write(self, dxl_id, addr, data) -> int:
        """Apply a write as the device does; returns the status error (0: done)."""
        t = self.tables[dxl_id]
        end = addr + len(data)
        if end > 256:
            return ERR_ACCESS
        starts = {self._owner.get(a) for a in range(addr, end)}
        if None in starts:
            self.errors.append((time.monotonic(), f"write to ID {dxl_id} at {addr}..{end - 1}: no such item"))
            return ERR_ACCESS
        if any(self.items[a][2] == "R" for a in starts):
            self.errors.append((time.monotonic(), f"write to ID {dxl_id}: read-only item at {addr}"))
            return ERR_ACCESS
        if addr < EEPROM_END and t[ADDR_TORQUE_ENABLE]:
            self.errors.append((time.monotonic(), f"write to ID {dxl_id}'s EEPROM area ({addr}) with torque on"))
            return ERR_ACCESS
        new = bytearray(t)
        new[addr:end] = data
        if addr <= ADDR_TORQUE_ENABLE < end and new[ADDR_TORQUE_ENABLE] > 1:
            return ERR_RANGE
        goal = int.from_bytes(new[116:120], "little", signed=True)
        if addr < 120 and end > 116 and new[ADDR_OPERATING_MODE] == 3:          # position control mode
            lo = int.from_bytes(new[52:56], "little", signed=True)
            hi = int.from_bytes(new[48:52], "little", signed=True)
            if not lo <= goal <= hi:
                return ERR_LIMIT
        t[:] = new
        if t[ADDR_TORQUE_ENABLE]:
            t[132:136] = t[116:120]                       # the horn gets to its goal at once
        self.log.append((time.monotonic(), "write", dxl_id, addr, bytes(data)))
        return 0

    def _sync_write(self, params):
        if len(params) < 4:
            self.errors.append((time.monotonic(), "SYNC_WRITE without address and length"))
            return
        addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
        body = params[4:]
        if n == 0 or len(body) % (n + 1):
            self.errors.append((time.monotonic(), f"SYNC_WRITE body of {len(body)} bytes is not "
                                                  f"a whole number of {n + 1}-byte entries"))
            return
        for k in range(0, len(body), n + 1):
            dxl_id, data = body[k], body[k + 1:k + 1 + n]
            if dxl_id in self.tables:
                self._write(dxl_id, addr, data)

    def _sync_read(self, params):
        addr, n = int.from_bytes(params[:2], "little"), int.from_bytes(params[2:4], "little")
        for dxl_id in params[4:]:
            if dxl_id in self.tables:
                self._status(dxl_id, 0, bytes(self.tables[dxl_id][addr:addr + n]))
