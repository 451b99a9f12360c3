"""protocol.mavlink: connection strings, the codec on hostile bytes, and the UDP link's peers."""

from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import Endpoint, LinkError, MavCodec, UdpLink, parse_endpoint


def test_parse_endpoint_forms_and_errors() -> None:
    assert parse_endpoint("udpin:127.0.0.1:14550") == Endpoint("in", "127.0.0.1", 14550)
    assert parse_endpoint("udp:127.0.0.1:5") == Endpoint("in", "127.0.0.1", 5)
    assert parse_endpoint("udpout:127.0.0.1:4560").mode == "out"
    for bad in ("tcp:1.2.3.4:5", "udpin:127.0.0.1", "udpin:127.0.0.1:x", "udpin:h:70000", ""):
        with pytest.raises(LinkError):
            parse_endpoint(bad)


def test_decode_counts_bad_input_and_keeps_good_packets() -> None:
    tx, rx = MavCodec(1, 1), MavCodec(255, 190)
    good = tx.encode(mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3))
    assert [m.get_type() for m in rx.decode(good)] == ["HEARTBEAT"]
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF
    assert rx.decode(bytes(corrupt)) == []
    assert rx.decode(good[:-4]) == []
    assert rx.decode(b"\x00\x01junk") == []
    assert len(rx.decode(good + good)) == 2
    assert rx.stats.packets_ok == 3 and rx.stats.packets_bad >= 3


def _sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_peers_only_after_add_and_the_table_keeps_the_most_recent() -> None:
    with UdpLink(Endpoint("in", "127.0.0.1", 0), auto_peers=False, max_peers=2) as link:
        senders = [_sender() for _ in range(3)]
        try:
            for s in senders:
                s.sendto(b"x", link.local_address)
            got = []
            for _ in range(100):
                got += link.recv_all()
                if len(got) == 3:
                    break
            assert len(got) == 3
            assert link.peers == {}, "nobody is a peer before a valid packet"
            a, b, c = (s.getsockname() for s in senders)
            link.add_peer(a)
            link.add_peer(b)
            link.add_peer(a)  # heard again: now the most recent
            link.add_peer(c)  # full: the one heard from longest ago (b) goes
            assert list(link.peers) == [a, c]
            link.send(b"hello")
            for s, expect in ((senders[0], True), (senders[1], False), (senders[2], True)):
                s.settimeout(0.2)
                try:
                    s.recv(10)
                    heard = True
                except TimeoutError:
                    heard = False
                assert heard is expect
        finally:
            for s in senders:
                s.close()


def test_udpout_to_localhost_binds_loopback() -> None:
    with UdpLink(Endpoint("out", "localhost", 9)) as link:
        assert link.local_address[0] == "127.0.0.1"
