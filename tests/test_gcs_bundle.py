"""One ground-station datagram per control period (fc/link/bundle.py, fc/process.py): the
bundle keeps packets whole and in order, and a real lockstep pair's ground station receives,
parsed by pymavlink's codec, exactly the packets the flight controller logged."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from fc.link.bundle import MAX_DATAGRAM_BYTES, PacketBundle
from protocol.mavlink import MavCodec, split_v2_packets
from tests.sitl_pair import SitlPair


@given(st.lists(st.binary(min_size=1, max_size=300), max_size=40),
       st.integers(min_value=1, max_value=1500))
def test_bundle_keeps_packets_whole_in_order_and_within_the_limit(
    packets: list[bytes], limit: int
) -> None:
    b = PacketBundle(limit)
    for p in packets:
        b.add(p)
    datagrams = b.take()
    assert b"".join(datagrams) == b"".join(packets)
    assert b.take() == []
    # every datagram is a run of whole packets: cut points fall on packet boundaries
    bounds = {0}
    for p in packets:
        bounds.add(max(bounds) + len(p))
    pos = 0
    for d in datagrams:
        assert d
        pos += len(d)
        assert pos in bounds
        assert len(d) <= limit or any(len(d) == len(p) for p in packets)
    # and no two neighbours could have shared a datagram
    for a, c in zip(datagrams, datagrams[1:], strict=False):
        first_of_next = next(p for p in packets if c.startswith(p))
        assert len(a) + len(first_of_next) > limit


def test_bundle_rejects_a_limit_below_one_byte() -> None:
    with pytest.raises(ValueError, match="limit"):
        PacketBundle(0)


def _fly_and_listen(tmp_path: Path, fc_args: list[str], packets_wanted: int
                    ) -> tuple[list[list[bytes]], list[bytes]]:
    """A lockstep pair and a ground station on the FC's port: the packets of each datagram it
    received (split by pymavlink's codec) and the FC's tlog records from the FC (system 1,
    component 1), as bytes."""
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))  # the FC sends to this port (--gcs PORT:0)
    gcs.settimeout(0.2)
    pair = SitlPair(tmp_path, lockstep=True, fc_args=fc_args, gcs_port=gcs.getsockname()[1])
    pair.start()
    codec = MavCodec(255, 190)
    datagrams: list[list[bytes]] = []
    try:
        end = time.monotonic() + 20.0
        while sum(map(len, datagrams)) < packets_wanted and time.monotonic() < end:
            try:
                data = gcs.recv(65535)
            except TimeoutError:
                continue
            msgs = codec.decode(data)
            assert b"".join(m.get_msgbuf() for m in msgs) == data, "a partial packet"
            datagrams.append([bytes(m.get_msgbuf()) for m in msgs])
    finally:
        gcs.close()
        pair.stop()
    assert sum(map(len, datagrams)) >= packets_wanted, pair.logs()
    assert pair.tlog is not None
    conn = mavutil.mavlink_connection(str(pair.tlog), dialect="common")
    logged = []
    while (m := conn.recv_match()) is not None:
        if m.get_srcSystem() == 1 and m.get_srcComponent() == 1 \
                and m.get_type() != "HIL_ACTUATOR_CONTROLS":
            logged.append(bytes(m.get_msgbuf()))
    return datagrams, logged


def _in_order(received: list[bytes], logged: list[bytes]) -> bool:
    it = iter(logged)
    return all(any(p == q for q in it) for p in received)


def test_lockstep_ground_station_gets_one_datagram_per_period_of_logged_packets(
    tmp_path: Path,
) -> None:
    datagrams, logged = _fly_and_listen(tmp_path, [], 300)
    received = [p for d in datagrams for p in d]
    # the 50 Hz streams (ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET,
    # ACTUATOR_CONTROL_TARGET) fall due in the same period: they travel together
    assert max(map(len, datagrams)) >= 4
    assert len(datagrams) < len(received) / 2
    assert all(len(b"".join(d)) <= MAX_DATAGRAM_BYTES for d in datagrams if len(d) > 1)
    # nothing lost, altered or reordered: the packets the FC logged, byte for byte
    assert _in_order(received, logged)
    types = {mavlink.mavlink_map[int.from_bytes(p[7:10], "little")].msgname for p in received}
    assert {"ATTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "HEARTBEAT"} <= types


def test_packet_per_datagram_flag_sends_each_packet_alone(tmp_path: Path) -> None:
    datagrams, logged = _fly_and_listen(tmp_path, ["--gcs-packet-per-datagram"], 100)
    assert {len(d) for d in datagrams} == {1}
    assert _in_order([d[0] for d in datagrams], logged)


def test_split_v2_packets_finds_each_packet_of_a_datagram_signed_or_not() -> None:
    plain = MavCodec(1, 1)
    signed = MavCodec(1, 1, signing_key=bytes(range(32)))
    msgs = [mavlink.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0),
            mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
            mavlink.MAVLink_statustext_message(6, b"hello", 0, 0)]
    packets = [plain.encode(msgs[0]), signed.encode(msgs[1]), plain.encode(msgs[2])]
    data = b"".join(packets)
    found = split_v2_packets(data)
    offsets = [sum(map(len, packets[:k])) for k in range(len(packets))]
    assert found == [(m.get_msgId(), o) for m, o in zip(msgs, offsets, strict=True)]
    assert split_v2_packets(data[:-1]) == found[:2]  # a truncated last packet is not counted
    assert split_v2_packets(b"\x00" + data) == []
