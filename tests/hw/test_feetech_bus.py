"""FeetechBus over the emulated bus: transactions, the error byte, timeouts, retries, faults, the handshake."""

import subprocess
import sys
import threading
import time

import pytest
from hw_helpers import GENEROUS_MARGIN_S, IDS

from jaxact.hw import feetech as ft
from jaxact.hw.emulator import FeetechEmulator
from jaxact.hw.feetech import (
    FeetechBus,
    FeetechChecksumError,
    FeetechHandshakeError,
    FeetechPortError,
    FeetechServoError,
    FeetechTimeoutError,
    FeetechValueError,
)


def test_ping_read_write_sync_read_sync_write(emu, bus):
    assert bus.ping(1) is True
    assert bus.read(3, "Model_Number") == 777
    assert bus.read(1, "Present_Position") == 2048
    bus.write(2, "Homing_Offset", -1024)
    assert bus.read(2, "Homing_Offset") == -1024
    assert emu.servo(2).regs[31:33] == bytes.fromhex("000C")  # sign-magnitude on the wire and in the servo
    assert bus.sync_read("Homing_Offset", [1, 2]) == {1: 0, 2: -1024}
    bus.sync_write("Goal_Position", {1: 1000, 3: 3000})
    assert bus.sync_read("Goal_Position", [1, 3, 5]) == {1: 1000, 3: 3000, 5: 2048}
    assert list(bus.sync_read("Present_Position", [6, 1, 4])) == [6, 1, 4]  # order of the request
    assert bus.read_raw(1, 56, 2) == bytes.fromhex("0008")
    assert [e.name for e in emu.instructions()][:3] == ["PING", "READ", "READ"]


def test_sync_write_and_read_move_servos(emu, bus):
    for servo_id in IDS:
        bus.write(servo_id, "Torque_Enable", 1)
    bus.sync_write("Goal_Position", {i: 2048 + 100 * i for i in IDS})
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        if bus.sync_read("Present_Position", IDS) == {i: 2048 + 100 * i for i in IDS}:
            break
        time.sleep(0.01)
    assert bus.sync_read("Present_Position", IDS) == {i: 2048 + 100 * i for i in IDS}
    assert bus.sync_read("Moving", IDS) == dict.fromkeys(IDS, 0)


def test_bad_requests_are_refused_before_anything_is_sent(emu, bus):
    before = len(emu.log)
    with pytest.raises(FeetechValueError, match="Present_Position \\(addr 56\\) is read-only"):
        bus.write(1, "Present_Position", 5)
    with pytest.raises(FeetechValueError, match="unknown STS3215 register 'Goal_Positon'.*Goal_Position"):
        bus.read(1, "Goal_Positon")
    with pytest.raises(FeetechValueError, match="Goal_Position = 40000"):
        bus.sync_write("Goal_Position", {1: 40000})
    with pytest.raises(FeetechValueError, match="servo id 254"):
        bus.read(254, "ID")
    with pytest.raises(FeetechValueError, match="distinct"):
        bus.sync_read("Present_Position", [1, 1])
    assert len(emu.log) == before


def test_error_byte_is_checked_on_every_sync_read_reply(emu, bus):
    emu.inject_error(4, 0x20)  # overload, latched
    with pytest.raises(FeetechServoError) as info:
        bus.sync_read("Present_Position", IDS)
    error = info.value
    assert (error.servo_id, error.register, error.faults, error.error_bits) == (4, "Present_Position",
                                                                              ["overload error"], 0x20)
    assert error.errors == {4: 0x20} and set(error.values) == set(IDS)  # what was read is kept for diagnostics
    assert "servo 4 on" in str(error) and "SYNC_READ Present_Position (addr 56)" in str(error)
    assert "overload error (error byte 0x20)" in str(error)
    # single reads, writes and pings check it too
    for call in (lambda: bus.read(4, "Present_Position"), lambda: bus.write(4, "Lock", 0), lambda: bus.ping(4)):
        with pytest.raises(FeetechServoError, match="servo 4"):
            call()
    # a fault is reported, never retried
    assert bus.failures == 0


def test_several_faulty_servos_are_all_named(emu, bus):
    emu.set_voltage(2, 130)
    emu.inject_error(5, 0x08)
    with pytest.raises(FeetechServoError) as info:
        bus.sync_read("Present_Position", IDS)
    assert info.value.errors == {2: 0x01, 5: 0x08}
    assert "servo 2" in str(info.value) and "servo 5: overcurrent error" in str(info.value)


def test_servo_names_appear_in_messages(emu):
    with FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S, servo_names={3: "elbow_flex"}) as bus:
        emu.inject_error(3, 0x20)
        with pytest.raises(FeetechServoError, match=r"servo 3 \(elbow_flex\)") as info:
            bus.read(3, "Present_Position")
        assert info.value.servo_name == "elbow_flex"


def test_timeout_is_wire_time_plus_margin():
    with FeetechEmulator(ids=[1]) as emu, FeetechBus(emu.port, latency_margin_s=0.01, return_delay_s=500e-6) as bus:
        # SYNC_READ of 2 bytes from 6 servos: 14 B out + 6 x 8 B back = 62 B = 0.62 ms at 1 Mbps
        assert bus.timeout_s(14, 48, 6) == pytest.approx(0.62e-3 + 6 * 500e-6 + 0.01)
        assert bus.timeout_s(8, 6, 1, eeprom=True) == pytest.approx(0.14e-3 + 500e-6 + 0.01 + bus.eeprom_write_s)
        assert bus.wire_time_s(100) == pytest.approx(1e-3)


def test_missing_servo_times_out_after_bounded_retries(emu):
    with FeetechBus(emu.port, latency_margin_s=0.02, retries=2) as bus:
        t0 = time.monotonic()
        assert bus.ping(9) is False
        elapsed = time.monotonic() - t0
        assert bus.failures == 3  # 1 + 2 retries, then it gives up
        assert elapsed < 1.0
        with pytest.raises(FeetechTimeoutError) as info:
            bus.read(9, "Present_Position")
        assert (info.value.servo_id, info.value.register, info.value.fault) == (9, "Present_Position", "no reply")
        assert "3 attempts" in str(info.value)
        assert isinstance(info.value, TimeoutError)


def test_silent_servo_in_a_sync_read_is_the_one_named(emu):
    emu.inject(3, "silent")
    with FeetechBus(emu.port, latency_margin_s=0.05, retries=1) as bus:
        with pytest.raises(FeetechTimeoutError, match="servo 3 on .*SYNC_READ Present_Position") as info:
            bus.sync_read("Present_Position", IDS)
        assert info.value.servo_id == 3
        assert "servo 2" not in str(info.value) and "servo 4" not in str(info.value)


def test_one_bad_checksum_is_retried(emu):
    emu.inject(2, "bad_checksum", count=1)
    with FeetechBus(emu.port, latency_margin_s=0.15) as bus:
        assert bus.read(2, "Present_Position") == 2048
        assert bus.failures == 1


def test_persistent_bad_checksum_is_an_error_naming_the_servo(emu):
    emu.inject(2, "bad_checksum")
    with FeetechBus(emu.port, latency_margin_s=0.05) as bus:
        with pytest.raises(FeetechChecksumError) as info:
            bus.sync_read("Present_Position", IDS)
        assert (info.value.servo_id, info.value.register, info.value.fault) == (2, "Present_Position", "bad checksum")
        assert bus.failures == 3


def test_garbage_before_replies_is_skipped(emu, bus):
    emu.inject(1, "garbage")
    emu.inject(4, "garbage", garbage=b"\xff\x01\x02\xff\xff\xfe")
    for _ in range(5):
        assert bus.sync_read("Present_Position", IDS) == dict.fromkeys(IDS, 2048)
    assert bus.read(4, "Model_Number") == 777
    assert bus.failures == 0


def test_truncated_reply_is_an_incomplete_packet(emu):
    emu.inject(5, "truncated")
    with FeetechBus(emu.port, latency_margin_s=0.05, retries=0) as bus:
        with pytest.raises(FeetechTimeoutError, match="incomplete status packet") as info:
            bus.read(5, "Present_Position")
        assert (info.value.servo_id, info.value.fault) == (5, "incomplete reply")


def test_late_reply_is_never_taken_for_the_next_request(emu):
    margin = 0.1
    emu.set_register(1, "Goal_Position", 1234)
    with FeetechBus(emu.port, latency_margin_s=margin, retries=0) as bus:
        emu.inject(1, "late", count=1, delay_s=margin * 1.4)  # after the timeout, inside the drain
        with pytest.raises(FeetechTimeoutError):
            bus.read(1, "Present_Position")  # its late reply carries 2048 (2 bytes, same shape as the next one)
        assert bus.read(1, "Goal_Position") == 1234
    with FeetechBus(emu.port, latency_margin_s=margin, retries=1) as bus:
        emu.inject(1, "late", count=1, delay_s=margin * 1.4)
        assert bus.read(1, "Goal_Position") == 1234  # the retry answers; the late reply was drained
        assert bus.failures == 1


def test_a_stale_reply_during_the_retry_is_told_apart(emu):
    emu.set_register(1, "Goal_Position", 1234)
    # attempt 1 gets no answer; before the retry's answer comes a reply shaped like attempt 1's (2 data bytes,
    # another value): a late reply that outlived the drain. The retry asked for 3 bytes, so it is skipped.
    stale = ft.status_packet(1, 0, ft.encode_value("Goal_Position", 999))
    emu.inject(1, "silent", count=1)
    emu.inject(1, "garbage", count=1, after=1, garbage=stale)
    with FeetechBus(emu.port, latency_margin_s=0.05, retries=1) as bus:
        assert bus.read(1, "Goal_Position") == 1234
        assert (bus.failures, bus.late_replies) == (1, 1)
    asked = [e.params for e in emu.instructions("READ")]
    assert asked == [bytes((42, 2)), bytes((42, 3))]


def test_a_servo_that_always_answers_late_is_a_timeout(emu):
    margin = 0.05
    emu.set_register(1, "Goal_Position", 1234)
    emu.inject(1, "late", delay_s=margin * 3.5)  # after the timeout and the drain, every time
    with FeetechBus(emu.port, latency_margin_s=margin, retries=2) as bus:
        with pytest.raises(FeetechTimeoutError) as info:
            bus.read(1, "Goal_Position")
        assert info.value.servo_id == 1 and info.value.fault in ("no reply", "late reply")


def test_replies_from_other_servos_are_skipped(emu, bus):
    # a stray, valid status packet of servo 2 (same length) arriving before servo 1's reply is not servo 1's
    emu.inject(1, "garbage", count=1, garbage=ft.status_packet(2, 0, ft.encode_value("Present_Position", 99)))
    assert bus.read(1, "Present_Position") == 2048
    assert bus.failures == 0


def test_handshake_passes_and_reports_servos(emu, bus):
    found = bus.check_servos(IDS, model_number=777)
    assert sorted(found) == IDS and {info.firmware for info in found.values()} == {(3, 10)}


def test_handshake_names_a_missing_servo():
    with FeetechEmulator(ids=[1, 2, 3, 5, 6]) as emu, FeetechBus(emu.port, latency_margin_s=0.05, retries=0) as bus:
        with pytest.raises(FeetechHandshakeError, match="no reply from servo 4 ") as info:
            bus.check_servos(IDS, model_number=777)
        assert (info.value.servo_id, info.value.fault) == (4, "missing servo")
        assert "1000000 baud" in str(info.value)


def test_handshake_names_a_wrong_model_number():
    with FeetechEmulator(ids=IDS, model_numbers={3: 2825}) as emu, \
            FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S) as bus:
        with pytest.raises(FeetechHandshakeError, match="servo 3 reports 2825, expected 777") as info:
            bus.check_servos(IDS, model_number=777)
        assert (info.value.servo_id, info.value.register, info.value.fault) == (3, "Model_Number", "wrong model number")


def test_handshake_names_differing_firmware():
    with FeetechEmulator(ids=IDS, firmwares={6: (3, 9)}) as emu, \
            FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S) as bus:
        with pytest.raises(FeetechHandshakeError, match="firmware versions differ.*servo 6 3.9"):
            bus.check_servos(IDS, model_number=777)
        bus.check_servos(IDS, model_number=777, same_firmware=False)


def test_handshake_at_the_wrong_baud_rate_finds_nobody(emu):
    with FeetechBus(emu.port, baudrate=500_000, latency_margin_s=0.02, retries=0) as bus:
        with pytest.raises(FeetechHandshakeError, match="servo 1, servo 2.*at 500000 baud"):
            bus.check_servos(IDS, model_number=777)
    with FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S) as bus:
        assert bus.ping(1)


def test_baud_rate_change_takes_effect_after_the_reply(emu):
    with FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S) as bus:
        bus.write(1, "Lock", 0)
        bus.write(1, "Baud_Rate", 1)  # acknowledged at the old rate
    with FeetechBus(emu.port, latency_margin_s=0.02, retries=0) as bus:
        assert not bus.ping(1) and bus.ping(2)
    with FeetechBus(emu.port, baudrate=500_000, latency_margin_s=GENEROUS_MARGIN_S) as bus:
        assert bus.ping(1) and bus.read(1, "Baud_Rate") == 1


def test_one_owner_per_port(emu):
    with FeetechBus(emu.port) as bus:
        with pytest.raises(FeetechPortError, match="already owned"):
            FeetechBus(emu.port)
        # another process: the exclusive lock on the device refuses it
        code = ("import sys; sys.path.insert(0, '.'); from jaxact.hw.feetech import FeetechBus, FeetechPortError\n"
                f"try:\n    FeetechBus({emu.port!r})\nexcept FeetechPortError as e:\n    print('refused', e)")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert out.stdout.startswith("refused") and "lock" in out.stdout.lower(), out.stdout + out.stderr
        assert bus.ping(1)
    with FeetechBus(emu.port) as bus:  # released on close
        assert bus.is_open
    with pytest.raises(FeetechPortError, match="/nonexistent/tty: cannot open"):
        FeetechBus("/nonexistent/tty")


def test_closed_bus_raises(emu):
    bus = FeetechBus(emu.port)
    bus.close()
    bus.close()
    with pytest.raises(FeetechPortError, match="closed"):
        bus.read(1, "ID")


def test_threads_share_a_bus_one_transaction_at_a_time(emu, bus):
    for servo_id in IDS:
        emu.set_register(servo_id, "Goal_Position", 100 * servo_id)
    errors = []

    def worker(servo_id):
        try:
            for _ in range(25):
                assert bus.read(servo_id, "Goal_Position") == 100 * servo_id
                assert bus.sync_read("Goal_Position", [servo_id, 7 - servo_id]) == {
                    servo_id: 100 * servo_id, 7 - servo_id: 100 * (7 - servo_id)}
        except BaseException as error:  # noqa: BLE001 - reported below
            errors.append(error)

    threads = [threading.Thread(target=worker, args=(i,)) for i in (1, 2, 3, 4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert errors == [] and bus.failures == 0
