"""The Feetech packet layer against byte sequences from the protocol (no serial port involved)."""

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxact.hw import feetech as ft

H = bytes.fromhex


# Byte sequences of the SCS/STS protocol 0 (Feetech's frame and checksum rule: ~(ID + LEN + INSTR + params)).
@pytest.mark.parametrize("packet, expected", [
    (ft.instruction_packet(1, ft.PING), "FF FF 01 02 01 FB"),
    (ft.status_packet(1), "FF FF 01 02 00 FC"),
    (ft.instruction_packet(ft.BROADCAST_ID, ft.PING), "FF FF FE 02 01 FE"),
    (ft.read_packet(1, 56, 2), "FF FF 01 04 02 38 02 BE"),  # READ Present_Position
    (ft.status_packet(1, 0, bytes((0x00, 0x08))), "FF FF 01 04 00 00 08 F2"),  # ... = 2048
    (ft.write_packet(1, 40, b"\x01"), "FF FF 01 04 03 28 01 CE"),  # Torque_Enable = 1
    (ft.write_packet(1, 31, ft.encode_value("Homing_Offset", -1024)), "FF FF 01 05 03 1F 00 0C CB"),
    (ft.sync_read_packet(56, 2, [1, 2, 3, 4, 5, 6]), "FF FF FE 0A 82 38 02 01 02 03 04 05 06 26"),
    (ft.sync_write_packet(42, 2, {1: ft.encode_value("Goal_Position", 2048), 2: ft.encode_value("Goal_Position", 2047)}),
     "FF FF FE 0A 83 2A 02 01 00 08 02 FF 07 37"),
])
def test_packets_match_the_protocol_bytes(packet, expected):
    assert packet == H(expected)


def test_instruction_codes_and_error_bits():
    assert (ft.PING, ft.READ, ft.WRITE, ft.REG_WRITE, ft.ACTION, ft.SYNC_READ, ft.SYNC_WRITE) == (
        0x01, 0x02, 0x03, 0x04, 0x05, 0x82, 0x83)
    assert ft.BROADCAST_ID == 0xFE
    assert ft.describe_error_bits(0x00) == []
    assert ft.describe_error_bits(0x21) == ["input voltage error", "overload error"]
    assert ft.describe_error_bits(0x2C) == ["overheat error", "overcurrent error", "overload error"]
    assert ft.describe_error_bits(0x40) == ["unknown error bits 0x40"]


def test_control_table_addresses_and_encodings():
    table = ft.CONTROL_TABLE
    assert (table["Model_Number"].address, table["Model_Number"].size) == (3, 2)
    assert (table["Homing_Offset"].address, table["Homing_Offset"].sign_bit) == (31, 11)
    assert (table["Goal_Position"].address, table["Goal_Position"].sign_bit) == (42, 15)
    assert (table["Present_Position"].address, table["Present_Position"].sign_bit) == (56, 15)
    assert table["Present_Load"].sign_bit == 10 and table["Present_Velocity"].sign_bit == 15
    assert table["Lock"].address == 55 and table["Torque_Enable"].address == 40
    assert table["Min_Position_Limit"].area == "eeprom" and table["Torque_Enable"].area == "sram"
    assert not table["Present_Position"].writable and table["Maximum_Acceleration"].writable
    # no two registers overlap
    spans = sorted((r.address, r.address + r.size) for r in table.values())
    assert all(a_end <= b_start for (_, a_end), (b_start, _) in zip(spans, spans[1:]))


def test_sign_magnitude_known_values_and_limits():
    assert ft.encode_value("Homing_Offset", -1024) == H("00 0C")  # bit 11 set
    assert ft.encode_value("Homing_Offset", 2047) == H("FF 07")
    assert ft.decode_value("Homing_Offset", H("FF 0F")) == -2047
    assert ft.encode_value("Goal_Position", -1) == H("01 80")
    assert ft.decode_value("Present_Load", H("0A 04")) == -10  # bit 10
    assert ft.decode_value("Present_Position", H("00 08")) == 2048
    with pytest.raises(ft.FeetechValueError, match="Homing_Offset = 2048.*2047"):
        ft.encode_value("Homing_Offset", 2048)  # the calibration edge case at the encoder's wrap
    with pytest.raises(ft.FeetechValueError, match="Torque_Enable = 256: outside 0..255"):
        ft.encode_value("Torque_Enable", 256)
    with pytest.raises(ft.FeetechValueError, match="expected an int"):
        ft.encode_value("Goal_Position", 1.5)
    with pytest.raises(ft.FeetechValueError, match="did you mean Present_Position"):
        ft.register("Present_Positon")


@given(st.integers(min_value=1, max_value=15).flatmap(
    lambda bit: st.tuples(st.just(bit), st.integers(-(2 ** bit - 1), 2 ** bit - 1))))
def test_sign_magnitude_round_trip(bit_value):
    bit, value = bit_value
    raw = ft.encode_sign_magnitude(value, bit)
    assert 0 <= raw < 2 ** (bit + 1)
    assert ft.decode_sign_magnitude(raw, bit) == value
    assert (raw >> bit) == (1 if value < 0 else 0)


@given(st.integers(1, 15), st.integers(0, 2 ** 16 - 1))
def test_sign_magnitude_decode_ignores_bits_above_the_sign(bit, raw):
    value = ft.decode_sign_magnitude(raw, bit)
    assert abs(value) <= 2 ** bit - 1
    assert ft.decode_sign_magnitude(raw & (2 ** (bit + 1) - 1), bit) == value


@given(st.sampled_from(sorted(ft.CONTROL_TABLE)), st.data())
def test_register_values_round_trip(name, data):
    reg = ft.CONTROL_TABLE[name]
    if reg.sign_bit is None:
        value = data.draw(st.integers(0, reg.max_raw))
    else:
        value = data.draw(st.integers(-(2 ** reg.sign_bit - 1), 2 ** reg.sign_bit - 1))
    encoded = ft.encode_value(reg, value)
    assert len(encoded) == reg.size
    assert ft.decode_value(reg, encoded) == value


packets = st.builds(ft.Packet, st.integers(0, ft.MAX_SERVO_ID), st.integers(0, 0x7F),
                    st.binary(max_size=20))


@given(packets)
def test_packet_round_trip(packet):
    frame = packet.to_bytes()
    assert frame[:2] == b"\xff\xff" and frame[3] == len(packet.params) + 2 and len(frame) == frame[3] + 4
    assert (sum(frame[2:]) & 0xFF) == 0xFF  # ID..CHK sums to 0xFF (Feetech's receiver check)
    parser = ft.PacketParser(status=True)
    parser.feed(frame)
    assert parser.next() == packet and parser.next() is None


@settings(max_examples=60)
@given(st.lists(packets, min_size=1, max_size=5), st.binary(max_size=12), st.randoms(use_true_random=False))
def test_parser_resyncs_over_garbage_and_any_chunking(packet_list, garbage, rnd):
    # garbage without a header byte before each packet; the stream arrives in random chunks
    garbage = bytes(b for b in garbage if b != 0xFF)
    stream = b"".join(garbage + p.to_bytes() for p in packet_list)
    parser = ft.PacketParser(status=True)
    found, position = [], 0
    while position < len(stream):
        step = rnd.randint(1, 7)
        parser.feed(stream[position:position + step])
        position += step
        while (item := parser.next()) is not None:
            found.append(item)
    assert found == packet_list


def test_parser_reports_a_bad_checksum_then_finds_the_next_packet():
    good = ft.status_packet(2, 0, b"\x10\x20")
    bad = bytearray(ft.status_packet(1, 0, b"\x00\x08"))
    bad[-1] ^= 0xFF
    parser = ft.PacketParser(status=True)
    parser.feed(bytes(bad) + good)
    first = parser.next()
    assert isinstance(first, ft.BadPacket) and first.servo_id == 1 and first.frame == bytes(bad)
    assert parser.next() == ft.Packet(2, 0, b"\x10\x20")


def test_parser_drops_impossible_headers_like_the_sdk():
    # id 0xFE in a status packet, LEN 0xFF, error byte > 0x7F: each start is dropped one byte at a time
    good = ft.status_packet(3)
    for prefix in (H("FF FF FE 02 00"), H("FF FF 01 FF"), H("FF FF 01 02 80"), H("FF"), H("FF FF FF")):
        parser = ft.PacketParser(status=True)
        parser.feed(prefix + good)
        assert parser.next() == ft.Packet(3, 0, b""), prefix.hex()


def test_instruction_parser_accepts_broadcast():
    parser = ft.PacketParser(status=False)
    parser.feed(ft.sync_read_packet(56, 2, [1, 2]))
    assert parser.next() == ft.Packet(0xFE, ft.SYNC_READ, bytes((56, 2, 1, 2)))


def test_frames_refuse_bad_ids_and_lengths():
    with pytest.raises(ft.FeetechValueError, match="servo id 255"):
        ft.instruction_packet(255, ft.PING)
    with pytest.raises(ft.FeetechValueError, match="LEN 252 exceeds 250"):
        ft.instruction_packet(1, ft.WRITE, bytes(250))
    with pytest.raises(ft.FeetechValueError, match="servo 2 data has 1 B, expected 2"):
        ft.sync_write_packet(42, 2, {1: b"\x00\x08", 2: b"\x00"})


def test_checksum_is_the_inverted_byte_sum():
    rnd = random.Random(0)
    for _ in range(50):
        body = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 30)))
        assert ft.checksum(body) == (255 - sum(body) % 256)
