"""
Benchmark of the OptiTrack ingest: prints numbers, asserts nothing.

1. NatNet 4.1 frame parser throughput (frames/s) with 2 and 20 rigid bodies (frames carry
   marker sets and labeled markers like Motive's), parser alone and the full client session
   (source check + parse + stream guard + clock mapping + axis conversion), and how fast the
   session rejects forged packets, all per second of this process's CPU time (the machine may
   be shared).  Goal: >= 50 000 frames/s for 2 bodies.
2. Emulator -> mocap_node (a separate process) -> subscriber latency p50/p99, measured from the
   emulator's transmit time to the subscription callback.  Goal: p99 < 2 ms.

Usage: python benchmarks/bench_mocap.py [--seconds S] [--latency-seconds S] [--no-ros]
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kf_board_ros.mocap import natnet  # noqa: E402
from kf_board_ros.mocap.client import NatNetSession  # noqa: E402
from kf_board_ros.mocap.emulator import BodyPose, EmulatorConfig, NatNetEmulator  # noqa: E402

V41 = (4, 1, 0, 0)


def frame_packet(n_bodies: int) -> bytes:
    bodies = tuple(natnet.RigidBodyData(i + 1, (0.1 * i, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0),
                                        0.0002, True) for i in range(n_bodies))
    frame = natnet.FrameOfData(1000, bodies, 0, 0, 12.5, 10**10, 10**10 + 20000,
                               10**10 + 40000, 0, 0, 0)
    return natnet.pack_frame(
        frame, V41, marker_sets=[(f'rb{i}', [(0.0, 0.0, 0.0)] * 3) for i in range(n_bodies)],
        labeled_markers=[((b.id << 16) | k, (0.0, 0.0, 0.0), 0.014, 0, 0.0)
                         for b in bodies for k in range(3)])


def throughput(n_bodies: int, seconds: float) -> tuple[float, float]:
    packet = frame_packet(n_bodies)
    payload = natnet.unpack_packet(packet)[1]
    count, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        for _ in range(1000):
            natnet.unpack_frame(payload, V41)
        count += 1000
    parser_rate = count / (time.process_time() - start)
    session = ready_session(n_bodies)
    raw = bytearray(packet)
    suffix = len(raw) - 4 - 50          # NatNet 4.1 suffix (+ end-of-data marker)
    ticks = [int.from_bytes(raw[suffix + o:suffix + o + 8], 'little') for o in (16, 24, 32)]
    step = 10_000_000 // 120            # 120 Hz on a 10 MHz host clock
    count, start = 0, time.process_time()
    while time.process_time() - start < seconds:
        for _ in range(1000):
            count += 1
            raw[4:8] = (1000 + count).to_bytes(4, 'little')  # fresh frame numbers
            for o, t in zip((16, 24, 32), ticks):             # ... captured one period later
                raw[suffix + o:suffix + o + 8] = (t + count * step).to_bytes(8, 'little')
            session.handle(bytes(raw), 2000.0 + count / 120, SERVER)
    session_rate = count / (time.process_time() - start)
    assert session.stats.rejected_total == 0 and session.stats.frames == count, \
        session.stats.rejected
    return parser_rate, session_rate


SERVER = ('127.0.0.1', 1510)


def ready_session(n_bodies: int) -> NatNetSession:
    """A session past the handshake (server info and model definitions answered)."""
    session = NatNetSession(server=SERVER)
    info = natnet.ServerInfo('bench', (3, 1, 0, 0), V41, 10_000_000, 1511, True,
                             '239.255.42.99')
    session.outgoing(0.0)
    session.handle(natnet.pack_server_info(info), 0.0, SERVER)
    session.outgoing(0.0)
    session.handle(natnet.pack_modeldef(
        [natnet.RigidBodyDescription(f'rb{i}', i + 1) for i in range(n_bodies)], V41), 0.0,
        SERVER)
    return session


def rejection_rates(seconds: float) -> tuple[float, float]:
    """Packets/s a session rejects: from a foreign address, and a frame +900 from the server."""
    session = ready_session(2)
    packet = frame_packet(2)
    session.handle(packet, 2000.0, SERVER)
    raw = bytearray(packet)
    raw[4:8] = (1900).to_bytes(4, 'little')
    forged = bytes(raw)
    rates = []
    for source in (('127.0.0.2', 1510), SERVER):
        count, start = 0, time.process_time()
        while time.process_time() - start < seconds:
            for _ in range(1000):
                session.handle(forged, 2000.001, source)
            count += 1000
        rates.append(count / (time.process_time() - start))
    assert session.stats.frames == 1
    return rates[0], rates[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def latency(seconds: float, rate: float) -> list[float]:
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import qos_profile_sensor_data

    port = free_udp_port()
    cfg = EmulatorConfig(multicast=True, data_port=port, rate=rate, up_axis='z', seed=1)

    def source(t: float) -> dict[str, BodyPose]:
        return {'board': BodyPose((t, 0.0, 0.0)), 'slider': BodyPose((0.1, 0.0, 0.05))}

    delays: list[float] = []
    context = rclpy.context.Context()
    rclpy.init(context=context)
    with NatNetEmulator(source, ['board', 'slider'], cfg) as emu:
        child = subprocess.Popen(
            [sys.executable, '-m', 'kf_board_ros.ros.mocap_node', '--ros-args', '-r',
             '__ns:=/kf_board', '-p', f'command_port:={emu.command_port}',
             '-p', f'data_port:={port}', '--log-level', 'warn'],
            cwd=Path(__file__).resolve().parents[1], start_new_session=True)
        node = rclpy.create_node('bench_mocap', context=context)
        received: list[tuple[float, float]] = []
        node.create_subscription(PoseStamped, '/kf_board/board/pose',
                                 lambda m: received.append((time.time(), m.pose.position.x)),
                                 qos_profile_sensor_data)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            end = time.monotonic() + 20.0
            while not received and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            received.clear()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            transmits = {round(p['board'].position[0], 4): c + cfg.latency
                         for c, p in dict(emu.captures).values()}
            for arrival, x in received:
                sent = transmits.get(round(x, 4))
                if sent is not None:
                    delays.append(arrival - sent)
        finally:
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=context)
            os.killpg(child.pid, signal.SIGINT)
            try:
                child.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
    return delays


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=1.0, help='per throughput run')
    parser.add_argument('--latency-seconds', type=float, default=5.0)
    parser.add_argument('--rate', type=float, default=240.0, help='emulator rate [Hz]')
    parser.add_argument('--no-ros', action='store_true', help='skip the latency part')
    args = parser.parse_args()
    for n in (2, 20):
        parser_rate, session_rate = throughput(n, args.seconds)
        print(f'natnet 4.1 parser, {n:2d} rigid bodies: {parser_rate:10.0f} frames/s '
              f'(session incl. stamps/axes: {session_rate:8.0f} frames/s)')
    foreign, implausible = rejection_rates(args.seconds)
    print(f'rejected forged packets: {foreign:10.0f} /s from a foreign address, '
          f'{implausible:8.0f} /s frame +900 from the server')
    if args.no_ros:
        return
    delays = sorted(latency(args.latency_seconds, args.rate))
    if not delays:
        print('emulator -> topic latency: no messages received')
        return
    p50 = delays[len(delays) // 2] * 1e3
    p99 = delays[min(len(delays) - 1, int(0.99 * len(delays)))] * 1e3
    print(f'emulator -> mocap_node -> topic latency ({len(delays)} msgs at {args.rate:g} Hz): '
          f'p50 {p50:.3f} ms, p99 {p99:.3f} ms, max {delays[-1] * 1e3:.3f} ms')


if __name__ == '__main__':
    main()
