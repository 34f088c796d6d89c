"""Loopback port helpers of the lab."""
from __future__ import annotations

import socket


def free_udp_port(host: str = '127.0.0.1') -> int:
    """A UDP port free on ``host`` at the time of the call (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def free_tcp_port(host: str = '127.0.0.1') -> int:
    """A TCP port free on ``host`` at the time of the call (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])
