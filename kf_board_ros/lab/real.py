"""One command for the real experiment: the lab pipeline on real hardware.

    real_lab --ev3-transport usb --natnet-server 192.168.1.10 --local-address 192.168.1.20 \\
        --total-mass 0.170 [--dry-run]

The virtual lab's stages with addresses instead of emulators:

  1. pre-flight: brick reachable, battery voltage, the motor on the configured port turns,
     Motive streaming with the named rigid bodies, the board tracked
     (:mod:`kf_board_ros.lab.preflight`);
  2. lab: motor_driver_node (ev3 back end) and mocap_node at those addresses, ready from the
     ROS graph, then the clocks: the board poses' stamps against this PC's clock;
  3. experiments: recorder + the experiment profile (identification run, held-out validation
     run), each stopped and checked;
  4. identify, doctor (with ``--calibration`` takes if given), held-out score, report.

``--dry-run`` does 1 and 2 (every check, no experiment) and stops. Exit status: 0 done,
2 bad options, 3 a stage failed, 4 a pre-flight check failed (each failed check printed with
what it measured and what to do), 130 interrupted.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import statistics
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from kf_board_ros.lab import processes
from kf_board_ros.lab.errors import LabError, StageError
from kf_board_ros.lab.exit_codes import (
    bad_input, ExitCode, guarded, stage_failed, STOPPED, usage_error)
from kf_board_ros.lab.pipeline import NAMESPACE, LabOptions, LabPipeline
from kf_board_ros.lab.preflight import (
    BrickAddress, Check, MotiveAddress, all_ok, check_brick, check_motive)
from kf_board_ros.lab.supervisor import Supervisor
from kf_board_ros.model.errors import ModelError


class PreflightError(LabError):
    """A pre-flight check failed (the checks are in ``checks``)."""

    def __init__(self, checks: Sequence[Check]) -> None:
        self.checks = list(checks)
        failed = [c for c in self.checks if not c.ok]
        super().__init__('pre-flight failed: ' + '; '.join(
            f'{c.name} ({c.measured})' for c in failed))


COMMAND = 'real_lab'
PREFLIGHT_FAILED = 4
# the exit status of a run by the exception that ended it (the module doc)
EXIT_CODES = (STOPPED, ExitCode((PreflightError,), PREFLIGHT_FAILED, '{err}'),
              stage_failed(StageError, LabError, ModelError, OSError))


@dataclasses.dataclass
class RealOptions(LabOptions):
    """A real run: the lab's options plus where the hardware is."""

    brick: BrickAddress = dataclasses.field(default_factory=BrickAddress)
    motive: MotiveAddress = dataclasses.field(default_factory=MotiveAddress)
    total_mass: float = 0.0                 # [kg] the board weighed
    min_battery: float = 7.0                # [V]
    max_clock_offset: float = 0.25          # [s] |pose age| allowed (latency + clock offset)
    dry_run: bool = False
    calibration: tuple[tuple[Path, float], ...] = ()   # recorded pulley takes (bag, kg)
    driver_parameters: dict = dataclasses.field(default_factory=dict)


class RealLabPipeline(LabPipeline):
    """The virtual lab's pipeline with the hardware at addresses (see module doc)."""

    o: RealOptions

    def __init__(self, options: RealOptions, supervisor: Supervisor,
                 say: Callable[[str], None] = print, **kwargs) -> None:
        super().__init__(options, supervisor, say, **kwargs)
        self.checks: list[Check] = []

    def run(self):
        """Pre-flight, lab (+ clocks); then, unless a dry run, the experiments and the tools."""
        self.o.run_dir.mkdir(parents=True, exist_ok=True)
        self.stage_preflight()
        self.stage_lab()
        if self.o.dry_run:
            self._progress('dry run: every check passed; nothing was recorded')
            self.stop_lab()
            return self.result
        self.stage_experiments()
        self.stop_lab()
        self.result.takes = list(self.o.calibration)
        self.stage_identify()
        self.stage_doctor()
        self.stage_score()
        self.stage_report()
        return self.result

    def _check(self, checks: list[Check]) -> None:
        for check in checks:
            self.say(check.line())
        self.checks += checks
        if not all_ok(checks):
            raise PreflightError(self.checks)

    def stage_preflight(self) -> None:
        """Stage 1: the brick and Motive, each over its own link, before any node uses it."""
        t = self._begin(f'pre-flight: EV3 brick ({self.o.brick.describe()}), Motive '
                        f'({self.o.motive.server_address})')
        self._check(check_brick(self.o.brick, min_battery=self.o.min_battery))
        self._check(check_motive(self.o.motive))
        self._end('preflight', t)

    def stage_lab(self) -> None:
        """Stage 2: the driver and mocap_node at the addresses, ready from the graph; clocks."""
        t = self._begin('lab: motor_driver_node (ev3) and mocap_node')
        b, m = self.o.brick, self.o.motive
        driver = processes.motor_driver_ev3(
            namespace=NAMESPACE, transport=b.transport, host=b.host, port=b.port,
            serial_device=b.serial_device if b.transport == 'serial' else None,
            motor_port=b.motor_port,
            extra={**({'serial_number': b.serial_number} if b.serial_number else {}),
                   **self.o.driver_parameters})
        mocap = processes.mocap(
            namespace=NAMESPACE, server_address=m.server_address,
            local_address=m.local_address, command_port=m.command_port,
            data_port=m.data_port, multicast=m.multicast, multicast_group=m.multicast_group)
        self._start_driver_and_mocap(driver, mocap, 'the brick', 'Motive')
        ages = self.sup.probe.stamp_ages(f'{NAMESPACE}/board/pose',
                                         processes.POSE, 1.0)
        if not ages:
            self._check([Check('clocks', False, 'no board pose in 1 s',
                               'mocap_node stopped publishing')])
        age = statistics.median(ages)
        self._check([Check('clocks', abs(age) <= self.o.max_clock_offset,
                           f'board poses arrive {age * 1e3:+.0f} ms after their capture '
                           f'stamp (median of {len(ages)})',
                           "the stamp is off this PC's clock: run mocap_node here or sync "
                           'the clocks (chrony/PTP)')])
        self._end('lab', t)

    def stop_lab(self) -> None:
        """Stop the nodes (the driver commands zero torque on its way out)."""
        self.sup.check('finishing the experiments')
        for name in ('mocap_node', 'motor_driver_node'):
            if name in self.sup.children:
                self.sup.stop(name)
        self._progress('  lab nodes stopped')

    def _weighed_mass(self) -> float:
        return self.o.total_mass


def build_parser() -> argparse.ArgumentParser:
    """Command-line options of real_lab."""
    ap = argparse.ArgumentParser(prog='real_lab', description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split('\n\n', 2)[2])
    ev3 = ap.add_argument_group('EV3 brick (motor_driver_node parameters of the same names)')
    ev3.add_argument('--ev3-transport', choices=('tcp', 'serial', 'usb'), default='usb')
    ev3.add_argument('--ev3-host', default='127.0.0.1', help='brick address (tcp)')
    ev3.add_argument('--ev3-port', type=int, default=5555, help='brick TCP port (tcp)')
    ev3.add_argument('--serial-device', default='/dev/rfcomm0', help='serial device (serial)')
    ev3.add_argument('--serial-number', default='', help='brick serial number (tcp unlock)')
    ev3.add_argument('--motor-port', choices=('A', 'B', 'C', 'D'), default='A')
    ev3.add_argument('--min-battery', type=float, default=7.0, help='[V] (default 7.0)')
    ev3.add_argument('-p', '--driver-param', action='append', default=[], metavar='NAME:=VALUE',
                     help='extra motor_driver_node parameter (motor model: stall_torque, '
                          'no_load_speed, gear_ratio, max_torque ...), repeatable')
    nat = ap.add_argument_group('Motive (mocap_node parameters of the same names)')
    nat.add_argument('--natnet-server', default='127.0.0.1', help='Motive PC address')
    nat.add_argument('--local-address', default='127.0.0.1',
                     help="this PC's address on the Motive LAN")
    nat.add_argument('--command-port', type=int, default=1510)
    nat.add_argument('--data-port', type=int, default=1511)
    nat.add_argument('--unicast', action='store_true', help='NatNet unicast (default multicast)')
    nat.add_argument('--multicast-group', default='239.255.42.99')
    nat.add_argument('--bodies', default='board,slider',
                     help='rigid body names in Motive: board first (default board,slider)')
    ap.add_argument('--total-mass', type=float, required=True, help='the board weighed [kg]')
    ap.add_argument('--calibration', action='append', default=[], metavar='BAG:KG',
                    help='a recorded pulley take and its hanging mass, repeatable')
    ap.add_argument('--experiment', default='config/lab_experiment.yaml')
    ap.add_argument('--validation', default='config/lab_validation.yaml')
    ap.add_argument('--twin-params', default='config/paper_experiment.yaml',
                    help="the twin's parameters before identification")
    ap.add_argument('--time-scale', type=float, default=1.0)
    ap.add_argument('--out', default='out/real', help='output directory (default out/real)')
    ap.add_argument('--run-dir', help='directory of this run (default OUT/run-<UTC time>)')
    ap.add_argument('--domain-id', type=int,
                    help='ROS_DOMAIN_ID (default: a free one, leased; the nodes run here)')
    ap.add_argument('--dry-run', action='store_true',
                    help='only the checks: pre-flight, nodes ready, clocks; nothing recorded')
    ap.add_argument('--verbose', action='store_true', help="echo every child's output")
    return ap


def _options(args: argparse.Namespace) -> RealOptions:
    """RealOptions from the parsed arguments (ValueError with the option's name)."""
    import yaml
    if not (0 < args.total_mass < 100):
        raise ValueError(f'--total-mass {args.total_mass} kg: expected 0 < m < 100')
    if not 0.05 <= args.time_scale <= 10:
        raise ValueError('--time-scale must be within [0.05, 10]')
    takes = []
    for item in args.calibration:
        bag, _, kg = item.rpartition(':')
        try:
            takes.append((Path(bag), float(kg)))
        except ValueError:
            raise ValueError(f'--calibration {item!r}: expected BAG:KG') from None
    extra = {}
    for item in args.driver_param:
        name, sep, text = item.partition(':=')
        if not sep or not name:
            raise ValueError(f'-p {item!r}: expected NAME:=VALUE')
        extra[name] = yaml.safe_load(text)
    bodies = tuple(b.strip() for b in args.bodies.split(',') if b.strip())
    if not bodies:
        raise ValueError('--bodies: at least the board')
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%d-%H%M%S')
    return RealOptions(
        run_dir=Path(args.run_dir) if args.run_dir else Path(args.out) / f'run-{stamp}',
        truth_file=None, experiment=Path(args.experiment), validation=Path(args.validation),
        twin_params=Path(args.twin_params), time_scale=args.time_scale, replay=False,
        pulley_masses=(),
        brick=BrickAddress(args.ev3_transport, args.ev3_host, args.ev3_port,
                           args.serial_device, args.serial_number, args.motor_port),
        motive=MotiveAddress(args.natnet_server, args.local_address, args.command_port,
                             args.data_port, not args.unicast, args.multicast_group, bodies),
        total_mass=args.total_mass, min_battery=args.min_battery, dry_run=args.dry_run,
        calibration=tuple(takes), driver_parameters=extra)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (see the module doc for the exit status)."""
    args = build_parser().parse_args(argv)
    status, options = guarded(COMMAND, (bad_input(ValueError),), lambda: _options(args))
    if status:
        return status
    if options.run_dir.exists() and any(options.run_dir.iterdir()):
        return usage_error(COMMAND, f'run directory {options.run_dir} exists and is not empty')
    echo = (lambda name, line: print(f'    {name}: {line}', flush=True)) if args.verbose else None
    status, sup = guarded(COMMAND, (bad_input(LabError),), lambda: Supervisor(
        domain_id=args.domain_id, log_dir=options.run_dir / 'logs', echo=echo))
    if status:
        return status
    print(f'real lab run in {options.run_dir} (ROS_DOMAIN_ID={sup.domain_id}; child logs in '
          f'{options.run_dir / "logs"})', flush=True)
    with sup.signals():
        try:
            status, result = guarded(COMMAND, EXIT_CODES, lambda: RealLabPipeline(
                options, sup, say=lambda s: print(s, flush=True)).run())
        finally:
            sup.close()
    if status == 0 and result is not None and result.report_md is not None:
        print(f'report: {Path(result.report_md).resolve()}')
    return status


if __name__ == '__main__':
    sys.exit(main())
