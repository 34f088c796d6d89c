"""
mocap_node: OptiTrack Motive (NatNet) -> geometry_msgs/PoseStamped on the plant topics.

A managed (lifecycle) node: configure opens the NatNet sockets, activate starts the receive
thread and the publishers, deactivate/cleanup undo it; ``autostart`` (default true) walks
through configure and activate at start-up.  Poses are stamped with the capture time (camera
mid-exposure mapped to the node clock), published with the sensor-data QoS, in REP-103 axes
(``up_axis`` says what Motive streams).  Bodies without valid tracking are not published.
``/diagnostics`` reports frame rate, drops, latency, last frame number and the bodies seen;
it is WARN while packets are being rejected (``rejected_<reason>`` counters).  Only datagrams
from ``server_address`` are used; the checks live in the pure core
(:class:`kf_board_ros.mocap.client.NatNetSession`, :mod:`kf_board_ros.mocap.guard`).

``rigid_bodies`` is a string list of ``MOTIVE_NAME:TOPIC`` (or ``MOTIVE_NAME=TOPIC``) entries,
e.g. ``['board:board/pose', 'slider:slider/pose']`` (relative topics resolve in the node
namespace).  On the command line quote the ':' form (``-p "rigid_bodies:=['board:board/pose']"``)
or use '=' (``-p rigid_bodies:=[board=board/pose]``).
"""
from __future__ import annotations

import ipaddress
import sys
import threading
import time
from typing import Any, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import (IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import InvalidTopicNameException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import qos_profile_sensor_data
from rclpy.validate_topic_name import validate_topic_name

from kf_board_ros.mocap.client import NatNetClient, NatNetSession, PoseSample, UdpTransport
from kf_board_ros.mocap.errors import MocapError
from kf_board_ros.ros._shell import run, ShellNode
from kf_board_ros.ros.parameter_names import MOCAP_NODE

DEFAULT_RIGID_BODIES = ['board:board/pose', 'slider:slider/pose']


class MocapConfig(NamedTuple):
    """Validated parameters of mocap_node."""

    server_address: str
    local_address: str
    multicast: bool
    multicast_group: str
    command_port: int
    data_port: int
    rigid_bodies: dict[str, str]
    frame_id: str
    up_axis: str


def parse_rigid_bodies(entries: list[str]) -> dict[str, str]:
    """Turn ['name:topic', ...] into {name: topic}; raise ValueError on a bad entry."""
    out: dict[str, str] = {}
    for entry in entries:
        entry = str(entry)
        cut = max(entry.rfind(':'), entry.rfind('='))  # topics contain neither
        name, topic = entry[:max(cut, 0)].strip(), entry[cut + 1:].strip()
        if cut < 0 or not name or not topic:
            raise ValueError(f"rigid_bodies entry {entry!r} is not 'MOTIVE_NAME:TOPIC'")
        if name in out:
            raise ValueError(f'rigid body {name!r} mapped twice')
        try:
            validate_topic_name(topic)
        except InvalidTopicNameException as err:
            raise ValueError(f'rigid_bodies entry {entry!r}: bad topic: {err}') from err
        out[name] = topic
    if len(set(out.values())) != len(out):
        raise ValueError(f'two rigid bodies share a topic: {entries}')
    return out


def _ipv4(text: str, what: str, multicast: bool = False) -> str:
    try:
        address = ipaddress.IPv4Address(text)
    except ValueError as err:
        raise ValueError(f'{what} {text!r} is not an IPv4 address: {err}') from err
    if multicast and not address.is_multicast:
        raise ValueError(f'{what} {text!r} is not a multicast address')
    return text


def parse_config(values: dict[str, Any]) -> MocapConfig:
    """Validate the parameter values of mocap_node; raise ValueError with the reason."""
    for port in ('command_port', 'data_port'):
        if not 0 <= int(values[port]) <= 65535:
            raise ValueError(f'{port} {values[port]} outside 0..65535')
    if values['up_axis'] not in ('y', 'z'):
        raise ValueError(f"up_axis must be 'y' or 'z', got {values['up_axis']!r}")
    if not str(values['frame_id']).strip():
        raise ValueError('frame_id must not be empty')
    bodies = parse_rigid_bodies(list(values['rigid_bodies']))
    if not bodies:
        raise ValueError('rigid_bodies is empty')
    return MocapConfig(
        _ipv4(values['server_address'], 'server_address'),
        _ipv4(values['local_address'], 'local_address'),
        bool(values['multicast']),
        _ipv4(values['multicast_group'], 'multicast_group', multicast=True),
        int(values['command_port']), int(values['data_port']), bodies,
        str(values['frame_id']), str(values['up_axis']))


def fill_pose(msg: PoseStamped, sample: PoseSample, frame_id: str) -> PoseStamped:
    """Copy a pose sample into a PoseStamped (stamp = capture time)."""
    ns = int(round(sample.stamp * 1e9))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
    msg.header.frame_id = frame_id
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in sample.position)
    q.x, q.y, q.z, q.w = (float(v) for v in sample.orientation)
    return msg


class MocapNode(ShellNode, LifecycleNode):
    """NatNet ingest node (see module doc)."""

    parameter_names = MOCAP_NODE

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('mocap_node', **kwargs)
        string = ParameterType.PARAMETER_STRING
        port_range = [IntegerRange(from_value=0, to_value=65535, step=1)]
        self.declare_parameter('server_address', '127.0.0.1', ParameterDescriptor(
            type=string, description='IPv4 address of the Motive host (command channel)'))
        self.declare_parameter('local_address', '127.0.0.1', ParameterDescriptor(
            type=string, description='IPv4 address of the local interface facing Motive'))
        self.declare_parameter('multicast', True, ParameterDescriptor(
            type=ParameterType.PARAMETER_BOOL,
            description='true: Motive streams multicast; false: unicast (keep-alives sent)'))
        self.declare_parameter('multicast_group', '239.255.42.99', ParameterDescriptor(
            type=string, description="Motive's multicast group (Streaming pane)"))
        self.declare_parameter('command_port', 1510, ParameterDescriptor(
            type=ParameterType.PARAMETER_INTEGER, integer_range=port_range,
            description='Motive command port (requests, server info, model definitions)'))
        self.declare_parameter('data_port', 1511, ParameterDescriptor(
            type=ParameterType.PARAMETER_INTEGER, integer_range=port_range,
            description='Motive data port (frames); 0 in unicast picks a free local port'))
        self.declare_parameter('rigid_bodies', DEFAULT_RIGID_BODIES, ParameterDescriptor(
            type=ParameterType.PARAMETER_STRING_ARRAY,
            description="Motive rigid-body name -> topic, entries 'NAME:TOPIC' or 'NAME=TOPIC'"))
        self.declare_parameter('frame_id', 'world', ParameterDescriptor(
            type=string, description='header.frame_id of the poses'))
        self.declare_parameter('up_axis', 'y', ParameterDescriptor(
            type=string, description="up axis Motive streams: 'y' (default, converted to "
                                     "REP-103 z-up by +90 deg about x) or 'z' (unchanged)"))
        self.declare_parameter('autostart', True, ParameterDescriptor(
            type=ParameterType.PARAMETER_BOOL,
            description='configure and activate at start-up'))
        self.refuse_unknown_parameters()
        self.add_on_set_parameters_callback(self.parameters_callback)
        self._config: MocapConfig | None = None
        self._client: NatNetClient | None = None
        self._publishers_by_name: dict[str, Any] = {}
        self._diag_pub: Any = None
        self._diag_timer: Any = None
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._errors = 0
        self._last_diag: tuple[float, int, dict[str, int]] = (time.monotonic(), 0, {})
        if self.get_parameter('autostart').value:
            if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
                self.trigger_activate()

    # -- parameters ---------------------------------------------------------------------------
    def _values(self, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
        names = ('server_address', 'local_address', 'multicast', 'multicast_group',
                 'command_port', 'data_port', 'rigid_bodies', 'frame_id', 'up_axis')
        values = {n: self.get_parameter(n).value for n in names}
        values.update(overrides or {})
        return values

    def parameters_callback(self, params: list[Any]) -> SetParametersResult:
        """Reject values that parse_config refuses; accepted ones apply at the next configure."""
        try:
            parse_config(self._values({p.name: p.value for p in params if p.name != 'autostart'}))
        except (ValueError, TypeError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        return SetParametersResult(successful=True)

    # -- lifecycle ----------------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Validate parameters, open the NatNet sockets, create publishers."""
        try:
            config = parse_config(self._values())
        except (ValueError, TypeError) as err:
            self.get_logger().error(f'bad parameters: {err}')
            return TransitionCallbackReturn.FAILURE
        try:
            transport = UdpTransport(
                server_address=config.server_address, local_address=config.local_address,
                multicast=config.multicast, multicast_group=config.multicast_group,
                command_port=config.command_port, data_port=config.data_port,
                clock=self.now_seconds)
        except MocapError as err:
            self.get_logger().error(str(err))
            return TransitionCallbackReturn.FAILURE
        session = NatNetSession(up_axis=config.up_axis,  # type: ignore[arg-type]
                                multicast=config.multicast,
                                server=(config.server_address, config.command_port))
        self._client = NatNetClient(session, transport, self.now_seconds)
        self._config = config
        for name, topic in config.rigid_bodies.items():
            self._publishers_by_name[name] = self.create_lifecycle_publisher(
                PoseStamped, topic, qos_profile_sensor_data)
        self._diag_pub = self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics', 10)
        self._diag_timer = self.create_timer(1.0, self.diagnostics_callback)
        self.get_logger().info(
            f'NatNet client to {config.server_address}:{config.command_port} '
            f'({"multicast " + config.multicast_group if config.multicast else "unicast"}, '
            f'data {transport.data_address}, command {transport.command_address}), '
            f'bodies {config.rigid_bodies}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the receive thread."""
        self._running.set()
        self._thread = threading.Thread(target=self._receive_loop, name='natnet-receive',
                                        daemon=True)
        self._thread.start()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop the receive thread."""
        self._stop_thread()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Close sockets and destroy publishers."""
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Same as cleanup, from any state."""
        self._teardown()
        return TransitionCallbackReturn.SUCCESS

    def _stop_thread(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _teardown(self) -> None:
        self._stop_thread()
        if self._client is not None:
            self._client.close()
            self._client = None
        for pub in self._publishers_by_name.values():
            self.destroy_lifecycle_publisher(pub)
        self._publishers_by_name = {}
        if self._diag_pub is not None:
            self.destroy_lifecycle_publisher(self._diag_pub)
            self._diag_pub = None
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None

    def destroy_node(self) -> None:
        """Stop the thread and close sockets before the node goes."""
        self._teardown()
        super().destroy_node()

    # -- work ---------------------------------------------------------------------------------
    def now_seconds(self) -> float:
        """The node clock [s] (the time base of the stamps)."""
        return self.get_clock().now().nanoseconds * 1e-9

    def _receive_loop(self) -> None:
        client, config = self._client, self._config
        assert client is not None and config is not None
        msg = PoseStamped()
        while self._running.is_set():
            try:
                for sample in client.poll(0.05):
                    pub = self._publishers_by_name.get(sample.name)
                    if pub is not None:
                        pub.publish(fill_pose(msg, sample, config.frame_id))
            except Exception as err:  # outermost boundary of the thread: log, count, go on
                if not self.context.ok():  # shutting down: publishers are gone
                    break
                self._errors += 1
                self.get_logger().error(f'NatNet receive failed: {err}',
                                        throttle_duration_sec=5.0)
                time.sleep(0.1)

    def diagnostics_callback(self) -> None:
        """Publish the link health on /diagnostics."""
        client, config = self._client, self._config
        if client is None or config is None or self._diag_pub is None:
            return
        st = client.stats
        session = client.session
        now = time.monotonic()
        last_t, last_frames, last_rejected = self._last_diag
        rate = (st.frames - last_frames) / max(now - last_t, 1e-6)
        rejected = {r: n - last_rejected.get(r, 0) for r, n in st.rejected.items()
                    if n > last_rejected.get(r, 0)}
        rejected_now = sum(rejected.values())
        self._last_diag = (now, st.frames, dict(st.rejected))
        if rejected_now:
            self.get_logger().warn(
                f'rejected {rejected_now} NatNet packets in {now - last_t:.1f} s: '
                + ', '.join(f'{r} {n}' for r, n in rejected.items())
                + f' (last: {st.last_error})')
        status = DiagnosticStatus(name=f'{self.get_name()}: NatNet',
                                  hardware_id=f'{config.server_address}:{config.command_port}')
        if session.server_info is None:
            status.level, status.message = DiagnosticStatus.WARN, 'waiting for server info'
        elif session.names is None:
            status.level, status.message = DiagnosticStatus.WARN, 'waiting for model definitions'
        elif rate <= 0.0:
            status.level, status.message = DiagnosticStatus.WARN, 'no frames'
        elif rejected_now:
            status.level = DiagnosticStatus.WARN
            status.message = (f'streaming {rate:.1f} Hz, rejected {rejected_now} packets ('
                              + ', '.join(f'{r} {n}' for r, n in rejected.items()) + ')')
        else:
            status.level, status.message = DiagnosticStatus.OK, f'streaming {rate:.1f} Hz'
        missing = sorted(set(config.rigid_bodies) - st.bodies_seen)
        values = {
            'frame_rate_hz': f'{rate:.2f}',
            'frames': st.frames, 'malformed': st.malformed, 'lost': st.lost,
            'duplicates': st.duplicates, 'invalid_bodies': st.invalid_bodies,
            'unnamed_bodies': st.unnamed_bodies, 'receive_errors': self._errors,
            'latency_ms': '' if st.last_latency is None else f'{st.last_latency * 1e3:.3f}',
            'last_frame_number': '' if st.last_frame_number is None else st.last_frame_number,
            'bodies_seen': ','.join(sorted(st.bodies_seen)),
            'bodies_missing': ','.join(missing),
            'natnet_version': '' if session.server_info is None else '.'.join(
                map(str, session.server_info.natnet_version)),
            'last_error': st.last_error,
            'rejected_total': st.rejected_total,
            **{f'rejected_{reason}': n for reason, n in st.rejected.items()},
            'stream_resets': st.stream_resets,
            'server_info_requests': st.server_info_requests,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    """Run mocap_node; a parameter of the wrong type or range is refused with exit status 1."""
    # e.g. `-p up_axis:=y`: YAML reads a bare y as the bool true; quote it: up_axis:="'y'"
    return run(MocapNode, args, name='mocap_node',
               hint=' (string values that YAML reads as bool or number need quotes, e.g. '
                    '-p "up_axis:=\'y\'")')


if __name__ == '__main__':
    sys.exit(main())
