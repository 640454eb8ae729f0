"""Glove and servo drivers against their pseudo-terminal emulators: protocols, faults, safety."""
import json
import time

import numpy as np
import pytest
import serial
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from foamlab.lab.hardware import (CyberGlove, CyberGloveEmulator, DynamixelEmulator, DynamixelServos,
                              GloveCalibration, GloveDisconnected, GloveTimeout, GloveUnplugged,
                              MaestroEmulator, MaestroServos, ServoError, TendonCalibration,
                              dynamixel_crc, guided_calibration, sensor_names)


def wait_for(predicate, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ------------------------------------------------------------------------- glove
@pytest.mark.parametrize("n", [18, 22])
def test_glove_reports_its_sensors_and_polls_records(n):
    with CyberGloveEmulator(n_sensors=n) as emu, CyberGlove(emu.port) as glove:
        assert glove.n_sensors == n and len(sensor_names(n)) == n
        raw = glove.read_raw()
        assert raw.shape == (n,) and raw.dtype.kind == "i" and 1 <= raw.min() and raw.max() <= 254
        assert glove.status() == {"initialized": True, "plugged_in": True}
        assert emu.commands[:2] == ["?S", "G"]


def test_glove_resynchronises_and_discards_bad_records():
    with CyberGloveEmulator() as emu, CyberGlove(emu.port) as glove:
        emu.garble(11)
        assert glove.read_raw().shape == (22,)
        emu.bad_record()
        assert glove.read_raw().min() >= 1                      # the record with a 0 was dropped
        assert glove.stats["bad_records"] == 1 and emu.commands.count("G") == 3


def test_glove_faults_are_clear_errors_and_never_hang():
    with CyberGloveEmulator() as emu, CyberGlove(emu.port, timeout=0.1, retries=2) as glove:
        emu.unplug()
        with pytest.raises(GloveUnplugged, match="not plugged"):
            glove.read_raw()
        emu.replug()
        emu.stall(1.0)
        t0 = time.monotonic()
        with pytest.raises(GloveTimeout, match="no valid record"):
            glove.read_raw()
        assert time.monotonic() - t0 < 0.6
        time.sleep(0.7)
        assert glove.read_raw().shape == (22,)                # the glove is back
        emu.vanish()
        with pytest.raises(GloveDisconnected, match="vanished"):
            glove.read_raw()
        with pytest.raises(GloveDisconnected, match="cannot open"):
            glove.reconnect(attempts=2, wait=0.01)


def test_glove_reconnects_when_the_port_comes_back(tmp_path):
    with CyberGloveEmulator() as emu:
        glove = CyberGlove(emu.port)
        glove.close()
        with pytest.raises(GloveDisconnected, match="closed"):
            glove.read_raw()
        assert glove.reconnect().read_raw().shape == (22,)
        glove.close()


def test_glove_streams_in_both_modes_and_stops_the_glove():
    with CyberGloveEmulator(stream_hz=200) as emu, CyberGlove(emu.port) as glove:
        polled = list(glove.stream(rate_hz=100, n=20))
        rate = (len(polled) - 1) / (polled[-1].time - polled[0].time)
        assert 80 < rate < 120
        streamed = list(glove.stream(mode="glove", n=20))
        assert len(streamed) == 20 and "S" in emu.commands
        assert wait_for(lambda: "stop" in emu.commands)
        assert glove.read_raw().shape == (22,)                # polling works after a stream
        with pytest.raises(ValueError, match="mode"):
            next(glove.stream(mode="fast"))


def test_two_point_calibration_recovers_joint_angles(tmp_path):
    with CyberGloveEmulator(noise=0.3, seed=4) as emu, CyberGlove(emu.port) as glove:
        with pytest.raises(ValueError, match="not calibrated"):
            glove.read_angles()
        lo, hi = np.full(22, 0.1), np.full(22, 1.2)
        readings = []
        for pose in (lo, hi):
            emu.set_angles(pose)
            readings.append(np.mean([glove.read_raw() for _ in range(30)], axis=0))
        glove.calibration = GloveCalibration.from_two_points(readings[0], lo, readings[1], hi)
        probe = np.linspace(0.2, 1.0, 22)
        emu.set_angles(probe)
        angles = np.mean([glove.read_angles() for _ in range(30)], axis=0)
        assert np.abs(angles - probe).max() < 0.02              # about a degree
        path = glove.calibration.save(tmp_path / "glove.json")
        again = GloveCalibration.load(path)
        assert np.allclose(again.gain, glove.calibration.gain) and again.names[4] == "index_mcp"
        assert json.loads(path.read_text())["sensors"][0]["name"] == "thumb_rotation"
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a foamlab glove calibration"):
        GloveCalibration.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="same raw value"):
        GloveCalibration.from_two_points([5, 5], [0, 0], [5, 9], [1, 1])


def test_guided_calibration_fits_every_sensor_from_three_poses():
    from foamlab.lab.hardware import CALIBRATION_POSES

    with CyberGloveEmulator(noise=0.3, seed=2) as emu, CyberGlove(emu.port) as glove:
        asked = []

        def ready(name, text):
            asked.append(name)
            emu.set_angles(dict((p[0], p[2]) for p in CALIBRATION_POSES)[name])

        cal = guided_calibration(glove, samples=10, ready=ready)
        assert asked == ["flat", "fist", "spread"] and glove.calibration is cal
        emu.set_angles(np.full(22, 0.4))
        assert np.abs(glove.read_angles() - 0.4).max() < 0.05


# ------------------------------------------------------------------------ servos
def test_maestro_compact_protocol_bytes_are_exactly_the_manuals():
    cal = TendonCalibration([6000, 6000], [7000, 7000])
    with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[0, 2], calibration=cal) as servos:
        servos.set_activations([0.0, 0.0])
        assert wait_for(lambda: len(emu.log) >= 2)
        assert bytes(emu.received) == bytes.fromhex("84007 02E 8402702E".replace(" ", ""))
        assert emu.targets[0] == emu.targets[2] == 6000 and servos.get_position(1) == 6000
    with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[3, 4], calibration=cal) as servos:
        servos.set_activations([0.0, 0.0])
        assert wait_for(lambda: emu.targets[3:5] == [6000, 6000])
        assert bytes(emu.received).startswith(bytes.fromhex("9F0203702E702E"))


def test_maestro_emulator_flags_framing_errors():
    with MaestroEmulator() as emu:
        port = serial.Serial(emu.port, 9600, timeout=0.5)
        port.write(bytes([0x84, 0x00, 0x80, 0x2E]))          # top bit set in a data byte
        port.write(bytes([0xA1]))
        assert port.read(2) == bytes([16, 0])                # serial protocol error: bit 4
        assert emu.errors and emu.targets[0] == 0
        port.close()


def test_dynamixel_sdk_talks_to_the_emulator():
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    with DynamixelEmulator(ids=[1, 2]) as emu:
        port = PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(57600)
        ph = PacketHandler(2.0)
        model, result, error = ph.ping(port, 1)
        assert (model, result, error) == (1060, COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 2, 64, 1) == (COMM_SUCCESS, 0)
        assert ph.write4ByteTxRx(port, 2, 116, 3000) == (COMM_SUCCESS, 0)
        value, result, _ = ph.read4ByteTxRx(port, 2, 132)
        assert (value, result) == (3000, COMM_SUCCESS)
        port.closePort()
    # the protocol notes' examples, byte for byte
    assert dynamixel_crc(bytes.fromhex("FFFFFD0001030001")).to_bytes(2, "little") == bytes.fromhex("194E")
    assert dynamixel_crc(bytes.fromhex("FFFFFD000109000374000002000 0".replace(" ", ""))) == 0x89CA


def test_dynamixel_goal_written_with_torque_off_is_taken_and_reached_when_torque_goes_on():
    """ROBOTIS e-Manual (X-series): Torque Enable = 1 locks the EEPROM area only; Goal
    Position (116) is RAM, writable with torque off. Drivers write the goal first so the
    horn does not jump when torque comes on."""
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    with DynamixelEmulator(ids=[1], position=1000) as emu:
        port = PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(57600)
        ph = PacketHandler(2.0)
        assert ph.write4ByteTxRx(port, 1, 116, 2500) == (COMM_SUCCESS, 0)       # torque off: taken
        assert ph.read4ByteTxRx(port, 1, 116)[:2] == (2500, COMM_SUCCESS)
        assert ph.read4ByteTxRx(port, 1, 132)[:2] == (1000, COMM_SUCCESS)       # the horn has not moved
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)           # torque on ...
        assert ph.read4ByteTxRx(port, 1, 132)[:2] == (2500, COMM_SUCCESS)       # ... and it goes to the goal
        port.closePort()
    assert not emu.errors


def test_dynamixel_emulator_keeps_the_control_tables_access_rules():
    from dynamixel_sdk import COMM_SUCCESS, PacketHandler, PortHandler

    from foamlab.lab.hardware.emulators import CONTROL_TABLES

    for model, (name, items) in CONTROL_TABLES.items():
        assert items[116][:3] == (4, "Goal Position", "RW") and items[64][:3] == (1, "Torque Enable", "RW")
        assert items[132][2] == "R" and items[11][3] == 3          # operating mode: position control
    with DynamixelEmulator(ids=[1], model_number=1020) as emu:
        port = PortHandler(emu.port)
        assert port.openPort() and port.setBaudRate(57600)
        ph = PacketHandler(2.0)
        assert ph.ping(port, 1)[:2] == (1020, COMM_SUCCESS)
        assert ph.read2ByteTxRx(port, 1, 38)[:2] == (1193, COMM_SUCCESS)      # XM430-W350's current limit
        assert ph.write1ByteTxRx(port, 1, 11, 4) == (COMM_SUCCESS, 0)         # EEPROM, torque off: ok
        assert ph.write1ByteTxRx(port, 1, 11, 3) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 11, 4) == (COMM_SUCCESS, 7)         # EEPROM, torque on: locked
        assert ph.write1ByteTxRx(port, 1, 7, 5) == (COMM_SUCCESS, 7)          # the ID too
        assert ph.write4ByteTxRx(port, 1, 132, 10) == (COMM_SUCCESS, 7)       # read-only
        assert ph.write1ByteTxRx(port, 1, 14, 0) == (COMM_SUCCESS, 7)         # no item there
        assert ph.write4ByteTxRx(port, 1, 116, 5000) == (COMM_SUCCESS, 6)     # beyond Max Position Limit
        assert ph.write1ByteTxRx(port, 1, 64, 2) == (COMM_SUCCESS, 4)         # torque enable is 0 or 1
        assert ph.write4ByteTxRx(port, 1, 116, 4000) == (COMM_SUCCESS, 0)     # RAM with torque on: ok
        assert ph.read4ByteTxRx(port, 1, 132)[:2] == (4000, COMM_SUCCESS)
        assert ph.write1ByteTxRx(port, 1, 64, 0) == (COMM_SUCCESS, 0)
        assert ph.write1ByteTxRx(port, 1, 9, 10) == (COMM_SUCCESS, 0)         # unlocked again
        port.closePort()
    with pytest.raises(ValueError, match="model_number"):
        DynamixelEmulator(model_number=9999)


def test_dynamixel_emulator_answers_a_bad_crc_with_the_crc_error():
    with DynamixelEmulator(ids=[1]) as emu:
        port = serial.Serial(emu.port, 57600, timeout=0.5)
        port.write(bytes.fromhex("FFFFFD00010300011900"))     # ping with a wrong CRC
        status = port.read(11)
        assert status[7] == 0x55 and status[8] == 3 and emu.errors
        port.close()


def test_dynamixel_servos_sync_write_and_leave_the_tendons_slack():
    cal = TendonCalibration([2000, 2100, 2200], [3000, 1100, 3200], units="ticks")
    with DynamixelEmulator(ids=[1, 2, 3]) as emu:
        with DynamixelServos(emu.port, ids=[1, 2, 3], calibration=cal, max_rate=100.0) as servos:
            assert emu.torque() == {1: True, 2: True, 3: True}
            servos.set_activations([1.0, 1.0, 0.5])
            assert wait_for(lambda: emu.goal_positions() == {1: 3000, 2: 1100, 3: 2700})
            assert servos.present_positions() == {1: 3000, 2: 1100, 3: 2700}
            assert any(entry[1] == "write" and entry[3] == 116 for entry in emu.log)
        assert wait_for(lambda: emu.goal_positions() == {1: 2000, 2: 2100, 3: 2200})  # slack on close
        assert emu.torque() == {1: False, 2: False, 3: False}


def test_dynamixel_servos_hold_the_tendons_slack_from_the_moment_torque_comes_on():
    cal = TendonCalibration([2000, 2100], [3000, 1100], units="ticks")
    with DynamixelEmulator(ids=[1, 2]) as emu:
        with DynamixelServos(emu.port, ids=[1, 2], calibration=cal):
            goal_writes = [e for e in emu.log if e[1] == "write" and e[3] == 116]
            torque_on = [e for e in emu.log if e[1] == "write" and e[3] == 64]
            assert emu.goal_positions() == {1: 2000, 2: 2100}      # before any command
            assert emu.log.index(goal_writes[0]) < emu.log.index(torque_on[0])


# ------------------------------------------------------------------------ safety
@pytest.fixture
def maestro():
    cal = TendonCalibration([6000, 6200, 6400], [7000, 5200, 7400])
    with MaestroEmulator() as emu:
        servos = MaestroServos(emu.port, channels=[0, 1, 2], calibration=cal, max_rate=1.0)
        yield emu, servos, cal
        servos.close()


def test_bad_input_never_reaches_the_motor_and_releases(maestro):
    emu, servos, cal = maestro
    servos.move_to([0.3, 0.3, 0.3])
    for bad in ([np.nan, 0, 0], [0, 0], [[0, 0, 0]], ["a", 0, 0]):
        with pytest.raises(ValueError):
            servos.set_activations(bad)
        assert servos.sent[-1][1].tolist() == [6000, 6200, 6400]   # released
    assert wait_for(lambda: emu.targets[:3] == [6000, 6200, 6400])


def test_commands_are_rate_limited_and_clamped(maestro):
    emu, servos, cal = maestro
    a = servos.set_activations([5.0, -3.0, 1.0])              # far out of range
    assert np.all(a <= 0.05 + 1e-9) and np.all(a >= 0)        # 1/s x at most 0.05 s
    servos.move_to([1.0, 1.0, 1.0])
    steps = np.diff([s[1] for s in servos.sent], axis=0)
    assert np.abs(steps[:, 0]).max() <= 1000 * 0.05 + 1      # never more than the limit per command


def test_tendons_go_slack_on_exceptions_and_interrupts():
    cal = TendonCalibration([6000], [7000])
    with MaestroEmulator() as emu:
        for exc in (RuntimeError, KeyboardInterrupt):
            with pytest.raises(exc):
                with MaestroServos(emu.port, channels=[0], calibration=cal, max_rate=100.0) as servos:
                    servos.move_to([1.0])
                    assert wait_for(lambda: emu.targets[0] == 7000)
                    raise exc()
            assert wait_for(lambda: emu.targets[0] == 6000)
            assert servos.closed


def test_uncalibrated_servos_refuse_activations():
    with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[0]) as servos:
        with pytest.raises(ValueError, match="calibrate"):
            servos.set_activations([0.5])
        servos.jog(0, 6500)
        with pytest.raises(ValueError, match="outside the device's range"):
            servos.jog(0, 9000)
        assert wait_for(lambda: emu.targets[0] == 6500)


def test_tendon_calibration_file_round_trip(tmp_path):
    cal = TendonCalibration([6000, 6100], [7000, 5100], names=("a", "b"), units="quarter-us")
    again = TendonCalibration.load(cal.save(tmp_path / "t.json"))
    assert again.names == ("a", "b") and again.to_device([1, 1]).tolist() == [7000, 5100]
    (tmp_path / "x.json").write_text("[]")
    with pytest.raises(ValueError, match="not a foamlab tendon calibration"):
        TendonCalibration.load(tmp_path / "x.json")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0, max_size=5))
def test_no_command_ever_leaves_the_calibrated_range(maestro, values):
    emu, servos, cal = maestro
    try:
        servos.set_activations(values)
    except ValueError:
        pass
    for _, targets in servos.sent:
        assert np.all(targets >= cal.low) and np.all(targets <= cal.high)
    for entry in emu.log:
        assert cal.low[entry[2]] <= entry[3] <= cal.high[entry[2]]


# ------------------------------------------------------ bad input gets a clear answer
def _open_fds():
    import os

    return len(os.listdir("/proc/self/fd"))


def test_a_wrong_port_is_named_with_what_to_try(tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    for make, device, emulator in (
            (lambda: CyberGlove(missing), "glove's", "CyberGloveEmulator"),
            (lambda: MaestroServos(missing, channels=[0]), "Maestro's", "MaestroEmulator"),
            (lambda: DynamixelServos(missing, ids=[1]), "Dynamixel bus's", "DynamixelEmulator")):
        with pytest.raises((GloveDisconnected, ServoError)) as info:
            make()
        msg = str(info.value)
        assert f"cannot open the {device} port {missing!r} (there is no such port" in msg, msg
        assert "list_ports" in msg and emulator in msg
    (tmp_path / "notes.txt").write_text("not a serial port")
    with pytest.raises(GloveDisconnected, match="not a serial port"):
        CyberGlove(str(tmp_path / "notes.txt"))


def test_a_port_may_be_given_as_a_path():
    from pathlib import Path

    with CyberGloveEmulator() as emu, CyberGlove(Path(emu.port)) as glove:
        assert glove.read_raw().shape == (22,)


def test_a_port_where_no_glove_answers_says_what_to_check_and_is_closed():
    with MaestroEmulator() as emu:                       # something that never answers ?S
        before = _open_fds()
        with pytest.raises(GloveTimeout, match="is the glove's interface unit switched on") as info:
            CyberGlove(emu.port, timeout=0.05, retries=1)
        assert "115200" in str(info.value) and "CyberGloveEmulator" in str(info.value)
        assert _open_fds() == before                     # the port was closed, not leaked
    with CyberGloveEmulator() as emu:
        before = _open_fds()
        with pytest.raises(ValueError, match="calibration is for 18 sensors"):
            CyberGlove(emu.port, calibration=GloveCalibration.identity(18))
        assert _open_fds() == before


def test_glove_timeouts_must_be_positive_so_nothing_hangs():
    with CyberGloveEmulator() as emu:
        for bad in (None, 0, -1, "soon"):
            with pytest.raises(ValueError, match="timeout"):
                CyberGlove(emu.port, timeout=bad)
        with pytest.raises(ValueError, match="retries"):
            CyberGlove(emu.port, retries=-1)


def test_sensor_bytes_that_read_like_an_error_code_are_a_record():
    """Sensor values 101, 103 at the end of a record spell 'e', 'g' (glove unplugged)."""
    with CyberGloveEmulator(noise=0.0, seed=5) as emu, CyberGlove(emu.port) as glove:
        raw = np.full(22, 120)
        raw[-2:] = [ord("e"), ord("g")]
        emu.set_angles(emu.true_offset + emu.true_gain * raw)
        assert glove.read_raw().tolist() == raw.tolist()
        assert all(r.raw.tolist() == raw.tolist() for r in glove.stream(mode="glove", n=3))
        emu.unplug()                                     # a real error is still one
        with pytest.raises(GloveUnplugged):
            glove.read_raw()


def test_bad_servo_settings_are_refused_before_any_motor_is_touched():
    cal3 = TendonCalibration([2048] * 3, [3048] * 3)
    with DynamixelEmulator(ids=[1, 2]) as emu:
        with pytest.raises(ValueError, match="the calibration has 3 tendons, the servos 2"):
            DynamixelServos(emu.port, ids=[1, 2], calibration=cal3)
        with pytest.raises(TypeError, match="TendonCalibration.load"):
            DynamixelServos(emu.port, ids=[1, 2], calibration="tendons.json")
        with pytest.raises(ValueError, match="max_rate"):
            DynamixelServos(emu.port, ids=[1, 2], max_rate=0)
        time.sleep(0.05)
        assert not emu.received and emu.torque() == {1: False, 2: False}
    with MaestroEmulator() as emu:
        with pytest.raises(ValueError, match="channels must be a list"):
            MaestroServos(emu.port, channels=5)
        with pytest.raises(ValueError, match="the calibration has 3 tendons"):
            MaestroServos(emu.port, channels=[0, 1], calibration=cal3)


def test_a_failed_dynamixel_start_switches_torque_off_again():
    with DynamixelEmulator(ids=[1, 2]) as emu:
        with pytest.raises(ServoError, match="no servo answered as ID 3 at 57600 baud"):
            DynamixelServos(emu.port, ids=[1, 2, 3])
        assert emu.torque() == {1: False, 2: False}      # 1 and 2 were enabled, then released
        with pytest.raises(ServoError, match="57600"):
            DynamixelServos(emu.port, ids=[1], baudrate=12345)


def test_activations_that_are_not_numbers_release_the_tendons(maestro):
    emu, servos, cal = maestro
    servos.move_to([0.3, 0.3, 0.3])
    with pytest.raises(ValueError, match="tendons released"):
        servos.set_activations(["a", 0, 0])
    assert servos.sent[-1][1].tolist() == [6000, 6200, 6400]
    servos.move_to([0.1, 0.1, 0.1])
    moved = len(servos.sent)
    with pytest.raises(ValueError, match="rate_hz"):
        servos.move_to([0.5, 0.5, 0.5], rate_hz=0)
    assert len(servos.sent) == moved                     # refused before it moved
    with pytest.raises(ValueError, match="tendon must be 0..2"):
        servos.get_position(3)


def test_uncalibrated_servos_point_to_the_calibration_tools():
    import foamlab.lab.widgets

    with MaestroEmulator() as emu, MaestroServos(emu.port, channels=[0]) as servos:
        with pytest.raises(ValueError, match="foamlab.lab.widgets.TendonCalibrationPanel"):
            servos.set_activations([0.5])
    assert hasattr(foamlab.lab.widgets, "TendonCalibrationPanel")


def test_guided_calibration_needs_at_least_one_sample():
    with CyberGloveEmulator() as emu, CyberGlove(emu.port) as glove:
        with pytest.raises(ValueError, match="samples must be a whole number >= 1"):
            guided_calibration(glove, samples=0)
        assert glove.calibration is None and "G" not in emu.commands
