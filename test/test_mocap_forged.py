"""Forged packets change nothing the NatNet client publishes (pure core, no sockets).

Two sessions see the same real stream (handshake, model definitions, 240 frames of a moving
board at 120 Hz on a realistic host clock); the attacked one also gets forged packets, from a
foreign address, from the server's address on another port, and spoofed from the server's
command port: the cases of issue 12 (clock frequency 2^62, a NatNet 3.0 announce, frame number
+900, host ticks +1000 s, board x + 5 m, random byte flips).  The published samples must be
identical, every forgery counted by reason.
"""
import random

import pytest

from kf_board_ros.mocap import natnet
from kf_board_ros.mocap.client import NatNetSession
from kf_board_ros.mocap.guard import GuardLimits, StreamGuard

V41 = (4, 1, 0, 0)
FREQ = 10_000_000
RATE = 120.0
SERVER = ('127.0.0.1', 1510)        # Motive's command port (replies come from here)
SERVER_DATA = ('127.0.0.1', 50123)  # Motive's data socket (frames)
FOREIGN = ('127.0.0.2', 1510)
SPOOF = ('127.0.0.1', 40001)        # the server's address, not its command port
OFFSET = 1000.0                     # local clock - host clock [s]
HOST_T0 = 5000.0                    # host time of the first capture [s]
N_FRAMES = 240
ATTACK_AT = 100                     # forgeries go in after this real frame
INFO = natnet.ServerInfo('Motive', (3, 1, 0, 0), V41, FREQ, 1511, True, '239.255.42.99')


def board_x(k):
    return 0.3 + 0.05 * k / RATE    # 5 cm/s


def real_frame(k, board=None, number=None, tick_shift=0):
    """(frame object, packet) of real frame k: captured on the camera grid, sent 4 ms later."""
    mid = round((HOST_T0 + k / RATE) * FREQ) + tick_shift
    tx = mid + 40_000
    x = board_x(k) if board is None else board
    bodies = (natnet.RigidBodyData(1, (x, 0.02, 0.0), (0.0, 0.0, 0.0, 1.0), 2e-4, True),
              natnet.RigidBodyData(2, (0.1, 0.05, 0.0), (0.0, 0.0, 0.0, 1.0), 2e-4, True))
    frame = natnet.FrameOfData(10_000 + k if number is None else number, bodies, 0, 0,
                               k / RATE, mid, mid + 30_000, tx, 0, 0, 0)
    return frame, natnet.pack_frame(frame, V41)


def arrival(k):
    jitter = random.Random(k).uniform(0.0, 0.0015)
    return HOST_T0 + k / RATE + 0.004 + OFFSET + 0.0003 + jitter


def modeldef():
    return natnet.pack_modeldef([natnet.RigidBodyDescription('board', 1),
                                 natnet.RigidBodyDescription('slider', 2)], V41)


def run(forgeries=()):
    """Feed the real stream (and forgeries: {after frame k: [(packet, source, dt)]})."""
    session = NatNetSession(server=SERVER)
    extra = {}
    for k, packet, source, dt in forgeries:
        extra.setdefault(k, []).append((packet, source, dt))
    samples = []
    t = HOST_T0 + OFFSET - 1.0
    session.outgoing(t)
    samples += session.handle(natnet.pack_server_info(INFO), t + 0.001, SERVER)
    session.outgoing(t + 0.002)
    samples += session.handle(modeldef(), t + 0.003, SERVER)
    assert session.ready
    for k in range(N_FRAMES):
        samples += session.handle(real_frame(k)[1], arrival(k), SERVER_DATA)
        for packet, source, dt in extra.get(k, ()):
            samples += session.handle(packet, arrival(k) + dt, source)
        session.outgoing(arrival(k))
    return session, samples


@pytest.fixture(scope='module')
def reference():
    session, samples = run()
    assert len(samples) == 2 * N_FRAMES
    assert session.stats.rejected_total == 0
    return samples


def server_info(**changes):
    return natnet.pack_server_info(INFO._replace(**changes))


def forged_frames():
    """The issue's forged frames, each built from the real frame they impersonate."""
    k = ATTACK_AT
    _, jump = real_frame(k + 1, number=10_000 + k + 900)           # frame number + 900
    _, ticks = real_frame(k + 1, tick_shift=1000 * FREQ)            # host ticks + 1000 s
    _, ahead = real_frame(k + 1, number=10_000 + k + 901, tick_shift=900 * FREQ // 120)
    _, board = real_frame(k + 1, board=board_x(k + 1) + 5.0)        # board x + 5 m
    return {'frame+900': jump, 'ticks+1000s': ticks, 'frame+900 with matching ticks': ahead,
            'board x+5m': board}


INFO_FORGERIES = {'clock 2^62': server_info(clock_frequency=2**62),
                  'NatNet 3.0 announce': server_info(natnet_version=(3, 0, 0, 0)),
                  'model definitions': natnet.pack_modeldef(
                      [natnet.RigidBodyDescription('slider', 1),
                       natnet.RigidBodyDescription('board', 2)], V41)}


@pytest.mark.parametrize('name', list(INFO_FORGERIES))
@pytest.mark.parametrize('source', [FOREIGN, SPOOF, SERVER])
def test_forged_server_description_changes_nothing(reference, name, source):
    packet = INFO_FORGERIES[name]
    forgeries = [(k, packet, source, 0.001) for k in range(ATTACK_AT, ATTACK_AT + 30, 3)]
    session, samples = run(forgeries)
    assert samples == reference
    expected = 'foreign_source' if source != SERVER else 'unsolicited'
    assert session.stats.rejected[expected] == len(forgeries)
    assert session.stats.rejected_total == len(forgeries)
    assert session.server_info == INFO


@pytest.mark.parametrize('name', list(forged_frames()))
@pytest.mark.parametrize('source', [FOREIGN, SERVER_DATA])
@pytest.mark.parametrize('when', [-0.002, 0.001])  # before / after the real frame k + 1
def test_forged_frames_change_nothing(reference, name, source, when):
    packet = forged_frames()[name]
    after_real = when > 0
    if after_real:  # right after the real frame k + 1 it impersonates
        forgeries = [(ATTACK_AT + 1, packet, source, when)]
    else:           # just before it
        forgeries = [(ATTACK_AT, packet, source, 1 / RATE + when)]
    session, samples = run(forgeries)
    assert samples == reference
    assert session.stats.rejected_total == 1
    reason = next(r for r, n in session.stats.rejected.items() if n)
    if source == FOREIGN:
        assert reason == 'foreign_source'
    elif after_real:
        assert reason in ('duplicate', 'frame_jump', 'tick_jump')
    else:
        assert reason in {'frame+900': ('frame_jump',), 'ticks+1000s': ('tick_jump',),
                          'frame+900 with matching ticks': ('tick_jump',),
                          'board x+5m': ('implausible_motion',)}[name]


def test_a_burst_of_consistent_forged_frames_cannot_take_over(reference):
    """30 self-consistent frames 900 ahead, sent in one burst between two real frames."""
    k = ATTACK_AT
    burst = [real_frame(k + 900 + j, number=10_000 + k + 900 + j)[1] for j in range(30)]
    forgeries = [(k, p, SERVER_DATA, 0.001 + 1e-5 * j) for j, p in enumerate(burst)]
    session, samples = run(forgeries)
    assert samples == reference
    assert session.stats.stream_resets == 0


def flipped(packet, rng, n):
    raw = bytearray(packet)
    for _ in range(n):
        raw[rng.randrange(4, len(raw))] ^= 1 << rng.randrange(8)
    return bytes(raw)


@pytest.mark.parametrize('seed', range(4))
def test_byte_flipped_copies_change_nothing(reference, seed):
    """Bit-flipped copies of real frames, from a foreign address and replayed from the
    server's (after the real frame), are all rejected."""
    rng = random.Random(seed)
    forgeries = []
    for k in range(ATTACK_AT, ATTACK_AT + 60):
        copy = flipped(real_frame(k)[1], rng, rng.randint(1, 3))
        forgeries.append((k, copy, rng.choice([FOREIGN, SERVER_DATA]), 0.0005))
    session, samples = run(forgeries)
    assert samples == reference
    assert session.stats.rejected_total == len(forgeries)


@pytest.mark.parametrize('seed', range(4))
def test_byte_flipped_frames_ahead_never_publish_a_far_pose(seed):
    """Flipped copies of the *next* frame arriving before it from the server's address: a flip
    that leaves a plausible frame can replace that one frame, but nothing far from the truth
    (no pose 2 m off) is ever published and the real stream keeps flowing."""
    rng = random.Random(100 + seed)
    forgeries = []
    for k in range(ATTACK_AT, ATTACK_AT + 60):
        copy = flipped(real_frame(k + 1)[1], rng, rng.randint(1, 3))
        forgeries.append((k, copy, SERVER_DATA, 1 / RATE - 0.002))
    session, samples = run(forgeries)
    assert len(samples) >= 2 * N_FRAMES - 2 * 60
    truth = {10_000 + k: board_x(k) for k in range(N_FRAMES)}
    limits = GuardLimits()
    reach = limits.position_slack + limits.max_speed / RATE  # what one plausible frame may do
    for s in samples:
        if s.name == 'board':
            assert abs(s.position[0] - truth[s.frame]) < reach
            stamp_truth = HOST_T0 + (s.frame - 10_000) / RATE + OFFSET
            assert abs(s.stamp - stamp_truth) < 0.06
    assert session.stats.stream_resets == 0
    assert samples[-1].frame == 10_000 + N_FRAMES - 1


def test_solicited_but_implausible_server_info_is_refused():
    session = NatNetSession(server=SERVER)
    session.outgoing(0.0)
    session.handle(server_info(clock_frequency=2**62), 0.01, SERVER)
    assert session.server_info is None
    assert session.stats.rejected['implausible_server_info'] == 1
    assert natnet.unpack_packet(session.outgoing(2.0)[0])[0] == natnet.MessageId.NAT_CONNECT
    session.handle(server_info(), 2.01, SERVER)
    assert session.server_info == INFO


def test_malformed_run_re_requests_the_server_description():
    """The bitstream changed under us (frames in 3.1 while we parse 4.1): after a run of
    malformed frames the session asks again and adopts the server's new answer."""
    session, _ = run()
    v31 = (3, 1, 0, 0)
    frame, _ = real_frame(N_FRAMES)
    packet = natnet.pack_frame(frame, v31)
    t = arrival(N_FRAMES)
    for j in range(10):
        session.handle(packet, t + j / RATE, SERVER_DATA)
    assert session.stats.server_info_requests == 1
    out = [natnet.unpack_packet(p)[0] for p in session.outgoing(t + 0.1)]
    assert natnet.MessageId.NAT_CONNECT in out and natnet.MessageId.NAT_REQUEST_MODELDEF in out
    session.handle(server_info(natnet_version=v31), t + 0.11, SERVER)
    assert session.server_info.natnet_version == v31
    session.handle(natnet.pack_modeldef([natnet.RigidBodyDescription('board', 1)], v31),
                   t + 0.12, SERVER)
    samples = session.handle(packet, t + 0.13, SERVER_DATA)
    assert [s.name for s in samples] == ['board']


def test_restart_of_the_stream_is_followed_after_a_confirmed_run():
    """Motive restarted: new frame numbers, new host epoch.  The guard rejects the first
    frames, then switches after confirm_frames spanning confirm_time, resets the clock and
    re-requests the server description; stamps follow the new epoch."""
    session, _ = run()
    published = []
    for j in range(60):
        mid = round((77.0 + j / RATE) * FREQ)
        frame = natnet.FrameOfData(5 + j, real_frame(0)[0].rigid_bodies, 0, 0, j / RATE, mid,
                                   mid + 30_000, mid + 40_000, 0, 0, 0)
        local = arrival(N_FRAMES) + 1.0 + j / RATE
        published += session.handle(natnet.pack_frame(frame, V41), local, SERVER_DATA)
    assert session.stats.stream_resets == 1
    assert session.stats.server_info_requests == 1
    assert published and len(published) >= 2 * (60 - 35)
    assert published[-1].stamp == pytest.approx(arrival(N_FRAMES) + 1.0 + 59 / RATE - 0.004,
                                                 abs=0.003)


def test_guard_limits_validate():
    with pytest.raises(ValueError):
        StreamGuard(GuardLimits(max_speed=0.0))
    with pytest.raises(ValueError):
        GuardLimits(confirm_frames=1).validate()



def test_frame_rate_change_is_followed():
    """Motive switched from 120 to 240 Hz: the frames no longer fit the learnt period; the run
    of new frames (judged without it) is confirmed and the stream goes on at 240 Hz."""
    session, _ = run()
    published = []
    base = real_frame(N_FRAMES - 1)[0]
    t0 = arrival(N_FRAMES - 1)
    for j in range(1, 241):
        mid = base.mid_exposure_ticks + round(j / 240 * FREQ)
        frame = base._replace(frame_number=base.frame_number + j, mid_exposure_ticks=mid,
                              data_received_ticks=mid + 30_000, transmit_ticks=mid + 40_000)
        published += session.handle(natnet.pack_frame(frame, V41), t0 + j / 240, SERVER_DATA)
    assert session.stats.stream_resets == 1
    assert len(published) >= 2 * (240 - 0.3 * 240)
    assert session.guard.period == pytest.approx(1 / 240, rel=1e-3)
    assert published[-1].frame == base.frame_number + 240


def test_real_stream_with_loss_jitter_and_a_stall_is_not_rejected():
    """What a real network and Motive do (lost frames, capture timing jitter of +-0.15 of a
    period, arrival jitter, a 1.5 s outage, a burst read after a 0.3 s stall of the reader)
    is never taken for a forgery."""
    rng = random.Random(7)
    session = NatNetSession(server=SERVER)
    session.outgoing(0.0)
    session.handle(natnet.pack_server_info(INFO), 0.001, SERVER)
    session.outgoing(0.002)
    session.handle(modeldef(), 0.003, SERVER)
    published, sent = [], 0
    for k in range(1200):
        if rng.random() < 0.05 or 400 <= k < 580:   # loss, and a 1.5 s outage
            continue
        frame, _ = real_frame(k)
        mid = frame.mid_exposure_ticks + round(rng.uniform(-0.15, 0.15) / RATE * FREQ)
        frame = frame._replace(mid_exposure_ticks=mid, data_received_ticks=mid + 30_000,
                               transmit_ticks=mid + 40_000 + rng.randrange(20_000))
        local = arrival(k) + rng.uniform(0.0, 0.004)
        if 800 <= k < 836:                           # reader stalled: read in one burst
            local = arrival(836) + 1e-5 * (k - 800)
        published += session.handle(natnet.pack_frame(frame, V41), local, SERVER_DATA)
        sent += 1
    assert session.stats.rejected_total == 0, session.stats.rejected
    assert len(published) == 2 * sent
    assert session.stats.stream_resets == 0


def test_a_garbage_flood_does_not_flood_motive_with_requests():
    session, _ = run()
    garbage = natnet.pack_packet(natnet.MessageId.NAT_FRAMEOFDATA, b'\xff' * 64)
    t = arrival(N_FRAMES)
    requests = 0
    for j in range(10_000):
        session.handle(garbage, t + j * 1e-5, SERVER_DATA)
        requests += sum(natnet.unpack_packet(p)[0] == natnet.MessageId.NAT_CONNECT
                        for p in session.outgoing(t + j * 1e-5))
    assert session.stats.malformed == 10_000
    assert requests == 1 and session.stats.server_info_requests == 1  # 0.1 s < retry interval



def _start(session):
    session.outgoing(0.0)
    session.handle(natnet.pack_server_info(INFO), 0.001, SERVER)
    session.outgoing(0.002)
    session.handle(modeldef(), 0.003, SERVER)


@pytest.mark.parametrize('late', [0.3, 0.8])
def test_a_late_first_frame_at_start_up_is_not_taken_for_a_forgery(late):
    """mocap_node (or the server) starting on a busy machine: the first frame the client
    reads was stamped (transmit tick) and then held `late` s before it went out; the sender
    then catches up in a burst stamped when sent, and the frames after it are on time.  The
    clock offset seeded from the first frame is `late` too high, so every later frame looks
    early; they are the real stream: none is rejected, no resync, and the stamps converge to
    the true capture times on the local clock."""
    session = NatNetSession(server=SERVER)
    _start(session)
    t_late = arrival(0) + late
    catch_up = int(late * RATE) - 1
    published = []
    for k in range(360):
        frame, packet = real_frame(k)
        local = arrival(k)
        if k == 0:
            local = t_late
        elif k <= catch_up:  # built in the catch-up burst: transmit tick = when it went out
            tx = round((t_late - OFFSET - 0.0005 + 1e-5 * k) * FREQ)
            packet = natnet.pack_frame(frame._replace(data_received_ticks=tx - 10,
                                                      transmit_ticks=tx), V41)
            local = t_late + 1e-5 * k
        published += session.handle(packet, local, SERVER_DATA)
    assert session.stats.rejected_total == 0, session.stats.rejected
    assert session.stats.stream_resets == 0
    assert session.stats.server_info_requests == 0
    assert len(published) == 2 * 360
    for s in published[-20:]:   # capture time on the local clock, within the network delay
        true = HOST_T0 + (s.frame - 10_000) / RATE + OFFSET
        assert s.stamp == pytest.approx(true, abs=0.001)


def test_the_start_up_settling_does_not_let_a_far_ahead_forgery_in():
    """Right after start-up, in the settling phase: a forged frame +900 with matching host
    ticks (7.5 s early against the mapping) is still rejected and changes nothing."""
    session = NatNetSession(server=SERVER)
    _start(session)
    published = []
    for k in range(3):
        published += session.handle(real_frame(k)[1], arrival(k), SERVER_DATA)
    _, ahead = real_frame(3, number=10_000 + 902, tick_shift=900 * FREQ // 120)
    assert session.handle(ahead, arrival(2) + 0.001, SERVER_DATA) == []
    for k in range(3, 60):
        published += session.handle(real_frame(k)[1], arrival(k), SERVER_DATA)
    assert session.stats.rejected == {**session.stats.rejected, 'tick_jump': 1}
    assert session.stats.rejected_total == 1
    assert [s.frame for s in published[::2]] == list(range(10_000, 10_060))


@pytest.mark.parametrize('skip_after', [2, 5])
def test_frames_skipped_before_the_period_is_known_are_not_a_new_stream(skip_after):
    """The sender fell behind right after start-up (a busy machine) and skipped 30 camera
    frames (numbers and captures stay on the grid), before the guard has learnt the period:
    the stream goes on, nothing rejected, no resync; a forged frame +900 on a capture one
    period later is still a frame_jump then."""
    session = NatNetSession(server=SERVER)
    _start(session)
    ks = list(range(skip_after)) + list(range(skip_after + 30, 200))
    published = []
    for j, k in enumerate(ks):
        if j == skip_after + 1:
            _, jump = real_frame(k, number=10_000 + k + 900)
            assert session.handle(jump, arrival(k) + 0.001, SERVER_DATA) == []
        published += session.handle(real_frame(k)[1], arrival(k), SERVER_DATA)
    assert session.stats.rejected_total == 1
    assert session.stats.rejected['frame_jump'] == 1
    assert session.stats.stream_resets == 0
    assert [s.frame - 10_000 for s in published[::2]] == ks
