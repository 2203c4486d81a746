"""The STS3215 emulator's servo model, seen through a plain serial client (FeetechBus) and its test API."""

import os
import signal
import subprocess
import sys
import time

import pytest
import serial
from hw_helpers import GENEROUS_MARGIN_S, IDS

from jaxact.hw import feetech as ft
from jaxact.hw.emulator import FeetechEmulator


def wait_until(condition, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def client(emu):
    return ft.FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S)


def test_any_serial_client_gets_protocol_replies(emu):
    with serial.Serial(emu.port, 1_000_000, timeout=1.0) as port:
        port.write(bytes.fromhex("FF FF 01 02 01 FB"))  # PING 1
        assert port.read(6) == bytes.fromhex("FF FF 01 02 00 FC")
        port.write(bytes.fromhex("FF FF 01 04 02 38 02 BE"))  # READ Present_Position
        assert port.read(8) == bytes.fromhex("FF FF 01 04 00 00 08 F2")  # 2048
        port.write(bytes.fromhex("FF FF FE 02 01 FE"))  # broadcast PING: every servo, ascending ids
        replies = port.read(36)
        assert [replies[i + 2] for i in range(0, 36, 6)] == IDS
        port.write(bytes.fromhex("FF FF 01 02 01 00"))  # bad checksum: dropped silently
        port.timeout = 0.1
        assert port.read(6) == b""
    assert emu.bad_packets == 1
    # a client that sets no speed at all (a plain file descriptor) talks at 1 Mbps
    fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, bytes.fromhex("FF FF 02 02 01 FA"))
        reply = b""
        deadline = time.monotonic() + 2.0
        while len(reply) < 6 and time.monotonic() < deadline:
            reply += os.read(fd, 6 - len(reply))
        assert reply == bytes.fromhex("FF FF 02 02 00 FB")
    finally:
        os.close(fd)


def test_eeprom_persists_only_when_written_unlocked(emu, bus):
    bus.write(1, "Min_Position_Limit", 100)  # Lock = 1 at power-on: live until power-off
    bus.write(2, "Lock", 0)
    bus.write(2, "Min_Position_Limit", 200)
    bus.write(2, "Goal_Velocity", 500)  # SRAM
    assert bus.sync_read("Min_Position_Limit", [1, 2]) == {1: 100, 2: 200}
    emu.power_cycle()
    assert bus.sync_read("Min_Position_Limit", [1, 2]) == {1: 0, 2: 200}
    assert bus.read(2, "Goal_Velocity") == 0 and bus.read(2, "Lock") == 1


def test_read_only_registers_ignore_writes(emu, bus):
    bus.write_raw(1, 3, b"\x00\x00")  # Model_Number: acknowledged, unchanged
    bus.write_raw(1, 56, b"\x10\x00")  # Present_Position
    assert bus.read(1, "Model_Number") == 777 and bus.read(1, "Present_Position") == 2048


def test_homing_offset_shifts_present_position(emu, bus):
    emu.set_position(1, 100)
    bus.write(1, "Homing_Offset", -1024)  # Present = Actual - Offset, wrapped to 0..4095
    assert bus.read(1, "Present_Position") == 1124
    bus.write(1, "Homing_Offset", 500)
    assert bus.read(1, "Present_Position") == 4096 - 400
    emu.set_position(1, 2047)  # "by hand", in the offset frame
    assert bus.read(1, "Present_Position") == 2047


def test_offset_calibration_with_torque_enable_128(emu, bus):
    emu.set_position(3, 3000)
    bus.write(3, "Torque_Enable", 128)
    assert bus.read(3, "Present_Position") == 2048 and bus.read(3, "Homing_Offset") == 952


def test_motion_under_velocity_and_acceleration_limits():
    time_scale = 4.0  # simulated seconds per real second
    with FeetechEmulator(ids=[1], time_scale=time_scale) as emu, client(emu) as bus:
        bus.write(1, "Acceleration", 10)  # 1000 step/s^2
        bus.write(1, "Goal_Velocity", 400)  # step/s
        bus.write(1, "Torque_Enable", 1)
        t0 = time.monotonic()
        bus.write(1, "Goal_Position", 2548)  # 500 steps: 0.4 s up to 400 step/s, 0.85 s at it, 0.4 s down
        time.sleep(0.8 / time_scale)
        moving_velocity = bus.read(1, "Present_Velocity")
        assert bus.read(1, "Moving") == 1 and 300 < moving_velocity <= 400
        assert wait_until(lambda: bus.read(1, "Moving") == 0, 3.0)
        elapsed_sim_s = (time.monotonic() - t0) * time_scale
        assert 1.6 < elapsed_sim_s < 3.0
        assert bus.read(1, "Present_Position") == 2548 and bus.read(1, "Present_Velocity") == 0


def test_goal_is_clamped_to_the_position_limits(emu, bus):
    bus.write(2, "Min_Position_Limit", 1000)
    bus.write(2, "Max_Position_Limit", 3000)
    bus.write(2, "Torque_Enable", 1)
    bus.write(2, "Goal_Position", 3900)
    assert wait_until(lambda: bus.read(2, "Present_Position") == 3000)
    bus.write(2, "Goal_Position", 10)
    assert wait_until(lambda: bus.read(2, "Present_Position") == 1000)


def test_torque_off_leaves_the_joint_to_the_hand(emu, bus):
    bus.write(4, "Torque_Enable", 1)
    emu.set_position(4, 1500)  # pushed away: a stiff servo drives back to its goal
    assert wait_until(lambda: bus.read(4, "Present_Position") == 2048)
    bus.write(4, "Torque_Enable", 0)
    emu.set_position(4, 1500)
    time.sleep(0.05)
    assert bus.read(4, "Present_Position") == 1500 and not emu.torque_enabled(4)


def test_overload_latches_until_power_cycle(emu, bus):
    bus.write(6, "Torque_Enable", 1)
    emu.obstruct(6, 2300, overload_after_s=0.5)  # the gripper closes on an object at 2300
    bus.write(6, "Goal_Position", 2800)
    assert wait_until(lambda: emu.register(6, "Status") & ft.ERROR_OVERLOAD, 2.0)
    assert not emu.torque_enabled(6)  # Unloading_Condition cut the torque
    with pytest.raises(ft.FeetechServoError, match="overload"):
        bus.read(6, "Present_Position")
    with pytest.raises(ft.FeetechServoError):
        bus.write(6, "Torque_Enable", 1)  # refused while latched (the ack carries the error)
    assert not emu.torque_enabled(6)
    emu.obstruct(6, None)
    emu.power_cycle(6)
    assert bus.read(6, "Status") == 0 and bus.read(6, "Present_Position") == 2300


def test_voltage_and_temperature_set_error_bits_without_latching(emu, bus):
    emu.set_voltage(1, 30)  # below Min_Voltage_Limit (4.0 V)
    with pytest.raises(ft.FeetechServoError, match="input voltage"):
        bus.ping(1)
    emu.set_voltage(1, 74)
    assert bus.ping(1)
    emu.set_temperature(2, 75)  # above Max_Temperature_Limit: overheat, in Unloading_Condition
    with pytest.raises(ft.FeetechServoError, match="overheat"):
        bus.read(2, "Present_Temperature")
    emu.set_temperature(2, 40)
    assert bus.read(2, "Present_Temperature") == 40 and bus.read(2, "Status") == 0


def test_id_change_replies_from_the_old_id(emu, bus):
    bus.write(5, "Lock", 0)
    bus.write(5, "ID", 9)  # the ack comes from id 5; afterwards the servo answers as 9
    assert bus.ping(9)
    bus.latency_margin_s = 0.05
    assert not bus.ping(5, retries=0)
    bus.latency_margin_s = GENEROUS_MARGIN_S
    emu.power_cycle()
    assert bus.read(9, "ID") == 9  # written unlocked: kept


def test_response_status_level_zero_answers_reads_only(emu):
    emu.set_register(1, "Response_Status_Level", 0)
    with ft.FeetechBus(emu.port, latency_margin_s=0.05, retries=0) as bus:
        with pytest.raises(ft.FeetechTimeoutError):
            bus.write(1, "Goal_Position", 100)
        assert bus.read(1, "Goal_Position") == 100 and bus.ping(1)


def test_reg_write_waits_for_action(emu, bus):
    bus.reg_write(1, "Goal_Position", 777)
    bus.reg_write(2, "Goal_Position", 778)
    assert bus.sync_read("Goal_Position", [1, 2]) == {1: 2048, 2: 2048}
    bus.action()
    assert bus.sync_read("Goal_Position", [1, 2]) == {1: 777, 2: 778}


def test_injected_faults_count_down(emu):
    emu.inject(1, "silent", count=2)
    with ft.FeetechBus(emu.port, latency_margin_s=0.05, retries=0) as bus:
        assert not bus.ping(1) and not bus.ping(1) and bus.ping(1)
    with pytest.raises(ValueError, match="unknown fault 'loud'"):
        emu.inject(1, "loud")


def test_instruction_log_and_waiting(emu, bus):
    bus.sync_read("Present_Position", IDS)
    bus.sync_write("Goal_Position", {1: 2000})
    emu.wait_for_instructions(2)
    names = [e.name for e in emu.instructions()]
    assert names == ["SYNC_READ", "SYNC_WRITE"]
    sync_write = emu.instructions("SYNC_WRITE")[0]
    assert sync_write.servo_id == ft.BROADCAST_ID and sync_write.params == bytes((42, 2, 1, 0xD0, 0x07))
    emu.wait_for_instructions(1, "SYNC_WRITE", timeout_s=0.1)
    with pytest.raises(TimeoutError):
        emu.wait_for_instructions(5, "SYNC_WRITE", timeout_s=0.05)


def test_timing_mode_delays_replies_by_wire_time_and_return_delay():
    with FeetechEmulator(ids=[1], timing=True) as emu, client(emu) as bus:
        emu.set_register(1, "Return_Delay_Time", 250)  # 500 us
        t0 = time.perf_counter()
        for _ in range(20):
            bus.ping(1)
        per_ping = (time.perf_counter() - t0) / 20
        assert per_ping >= 500e-6 + 60e-6


def test_link_and_command_line(tmp_path):
    link = tmp_path / "so101"
    proc = subprocess.Popen([sys.executable, "-m", "jaxact.hw.emulator", "--ids", "1-3", "--link", str(link)],
                            stdout=subprocess.PIPE, text=True, cwd=os.getcwd(),
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        line = proc.stdout.readline()
        assert "servos [1, 2, 3]" in line and str(link) in line
        with ft.FeetechBus(str(link), latency_margin_s=GENEROUS_MARGIN_S) as bus:
            assert bus.check_servos([1, 2, 3], model_number=777)
            assert not bus.ping(4, retries=0)
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    assert not link.exists()
    with FeetechEmulator(ids=[1], link=link) as emu:
        assert os.readlink(link) == emu.port
