"""The virtual lab's pipeline: hidden board -> hardware nodes -> experiments -> bags ->
identify + doctor -> twins beside the replayed experiment -> report.

Every process is a child of one :class:`~kf_board_ros.lab.supervisor.Supervisor` (one leased
ROS domain, localhost discovery); a child that dies stops the run with its name and last output.

Stages (each checks that it produced its output):
  1. truth:       the hidden board (config/lab_truth.yaml, or a random effect id + seed) written
                  to RUN/truth/truth.yaml, read only by the truth_board process;
  2. lab:         truth_board (EV3 emulator + NatNet emulator around one simulation),
                  motor_driver_node (backend ev3, TCP), mocap_node (NatNet multicast);
  3. experiments: for the identification and the validation profile: recorder + torque_profile_node
                  -> RUN/bags/<name> (the validation run is held out from identify and doctor);
  4. identify:    identify BAG --total-mass (the board weighed) -> RUN/identify/identified.yaml;
  5. doctor:      doctor BAG --total-mass -> RUN/doctor/report.json (cause, extended params);
                  when it reports floor_slope and direction_dependent_friction tied (or one
                  confounded, the board turned around advised), the lab records the takes that
                  separate them (:func:`separating_takes`): the board turned around (truth_board
                  --heading -1), the identification profile again -> RUN/bags/turned, and the
                  doctor on both takes jointly -> RUN/doctor (the one-take diagnosis kept in
                  RUN/doctor_one_take);
  6. replay:      replayer(validation bag) beside three sim_node twins (before = the twin's own
                  parameters, identified, identified + extended), recorded -> RUN/bags/replay;
  7. report:      RUN/report.md + PNGs: measured vs twins, the named cause vs the hidden one,
                  held-out RMSE before/after and the gain.
"""
from __future__ import annotations

import dataclasses
import json
import math
import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from kf_board_ros.lab import processes
from kf_board_ros.lab.checks import (
    StreamSummary,
    pulley_take_issue,
    summarize_stream,
)
from kf_board_ros.lab.errors import StageError
from kf_board_ros.model.profile import TorqueProfile
from kf_board_ros.lab.supervisor import Child, Supervisor
from kf_board_ros.lab.truth import Truth, draw_truth, load_truth, truth_yaml

NAMESPACE = processes.NAMESPACE
TWINS = ('before', 'identified', 'extended')
#: recordings of one pulley take at most (the first and two repeats when a stream gap spoils it)
PULLEY_ATTEMPTS = 3


@dataclasses.dataclass
class LabOptions:
    """What one lab run does (paths relative to the working directory)."""

    run_dir: Path
    truth_file: Path | None = Path('config/lab_truth.yaml')
    effect: str | None = None              # draw a random truth with this effect id ('random')
    seed: int = 0
    experiment: Path = Path('config/lab_experiment.yaml')
    validation: Path = Path('config/lab_validation.yaml')
    twin_params: Path = Path('config/paper_experiment.yaml')
    time_scale: float = 1.0               # multiplies the profiles' times (CI: shorter runs)
    replay: bool = True                   # stage 6 (twins beside the replayed experiment)
    identify_timeout: float = 600.0
    doctor_timeout: float = 900.0
    settle: float = 1.5                   # [s] board at rest before each experiment
    until: str = 'report'                 # stop after this stage (STAGES)
    pulley_masses: tuple[float, ...] = (0.05, 0.08)   # [kg] calibration takes (() : none)
    separating_takes: bool = True         # record the takes a tie asks for (turned around)


STAGES = ('truth', 'lab', 'experiments', 'calibration', 'identify', 'doctor', 'score', 'replay',
          'report')


@dataclasses.dataclass
class LabResult:
    """What the run produced (paths) and its headline numbers."""

    run_dir: Path
    truth: Truth | None = None
    hidden_effects: list[str] = dataclasses.field(default_factory=list)
    bags: dict[str, Path] = dataclasses.field(default_factory=dict)
    identified_yaml: Path | None = None
    identify_report: dict[str, Any] | None = None
    takes: list[tuple[Path, float]] = dataclasses.field(default_factory=list)
    doctor_report: dict[str, Any] | None = None
    #: the one-take diagnosis when the lab recorded separating takes and ran the doctor again
    doctor_one_take: dict[str, Any] | None = None
    extended_yaml: Path | None = None
    scores: dict[str, float] = dataclasses.field(default_factory=dict)
    cycle_scores: dict[str, float] = dataclasses.field(default_factory=dict)
    live_scores: dict[str, float] = dataclasses.field(default_factory=dict)
    report_md: Path | None = None
    stage_times: dict[str, float] = dataclasses.field(default_factory=dict)


class LabPipeline:
    """Runs the stages with a supervisor; ``say`` prints progress lines."""

    def __init__(self, options: LabOptions, supervisor: Supervisor,
                 say: Callable[[str], None] = print, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.o = options
        self.sup = supervisor
        self.say = say
        self.clock = clock
        self.t_start = clock()
        self.result = LabResult(options.run_dir)
        self.ports: dict[str, Any] = {}
        self._stage = 0

    # -- helpers --------------------------------------------------------------------------------
    def _progress(self, text: str) -> None:
        self.say(f'[lab {self.clock() - self.t_start:6.1f} s] {text}')

    def _begin(self, title: str) -> float:
        self._stage += 1
        self._progress(f'stage {self._stage}: {title}')
        return self.clock()

    def _end(self, key: str, started: float) -> None:
        self.result.stage_times[key] = self.clock() - started

    def _need(self, path: Path, stage: str) -> Path:
        if not path.exists():
            raise StageError(f'stage {stage} did not produce {path}')
        return path

    # -- stages ---------------------------------------------------------------------------------
    def run(self) -> LabResult:
        """All stages in order; returns the result (raises LabError subclasses on failure)."""
        self.o.run_dir.mkdir(parents=True, exist_ok=True)
        last = STAGES.index(self.o.until)
        steps = [('truth', self.stage_truth), ('lab', self.stage_lab),
                 ('experiments', self.stage_experiments),
                 ('calibration', self.stage_calibration), ('identify', self.stage_identify),
                 ('doctor', self.stage_doctor), ('score', self.stage_score),
                 ('replay', self.stage_replay), ('report', self.stage_report)]
        for index, (name, stage) in enumerate(steps):
            if index > last:
                self._progress(f'stopping after stage {self.o.until!r} (--until)')
                break
            if name == 'replay' and not self.o.replay:
                continue
            if name == 'identify':
                self.stop_lab()
            stage()
        if last < STAGES.index('identify'):
            self.stop_lab()
        return self.result

    def stage_report(self) -> None:
        """Stage 8: the report."""
        from kf_board_ros.lab.report import write_report
        t = self._begin('report')
        self.result.report_md = write_report(self.result, self.o, self)
        self._end('report', t)

    def stage_truth(self) -> Truth:
        """Stage 1: build (or load) the hidden truth and write it for truth_board."""
        t = self._begin('hidden truth board')
        from kf_board_ros.model.params import BoardParams, load_params
        if self.o.effect is not None:
            base = load_params(self.o.twin_params) if self.o.twin_params else \
                BoardParams.paper_experiment()
            # the lab's instruments (motor, mocap) stay those of the truth file: only the hidden
            # board is drawn
            hardware = load_truth(self.o.truth_file).hardware if self.o.truth_file else None
            truth = draw_truth(self.o.effect, self.o.seed, base, hardware)
            origin = f'drawn: effect {self.o.effect!r}, seed {self.o.seed}'
        else:
            assert self.o.truth_file is not None
            truth = load_truth(self.o.truth_file)
            origin = f'from {self.o.truth_file}'
        path = self.o.run_dir / 'truth' / 'truth.yaml'
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(truth_yaml(truth, header=f'hidden truth of this lab run ({origin}); only '
                                                 'truth_board reads it'))
        self.result.truth = truth
        self.result.hidden_effects = truth.effects
        self._progress(f'  truth {origin}; hidden until the report ({len(truth.effects)} '
                       f'effect(s) on)')
        self._end('truth', t)
        return truth

    def stage_lab(self) -> None:
        """Stage 2: truth_board, then motor_driver_node and mocap_node against it."""
        t = self._begin('virtual lab: truth_board (EV3 + NatNet emulators), motor_driver_node, '
                        'mocap_node')
        self._start_lab()
        self._end('lab', t)

    def _start_lab(self, heading: int = 1) -> None:
        """truth_board (the board turned around for ``heading`` -1), motor_driver_node and
        mocap_node against it."""
        from kf_board_ros.lab.netutil import free_tcp_port, free_udp_port
        truth = self.result.truth
        assert truth is not None
        group = '239.255.42.99'
        self.ports = {'ev3': free_tcp_port(), 'natnet_command': free_udp_port(),
                      'natnet_data': free_udp_port(), 'group': group}
        rig = processes.truth_board(
            self.o.run_dir / 'truth' / 'truth.yaml', ev3_port=self.ports['ev3'],
            natnet_command_port=self.ports['natnet_command'],
            data_port=self.ports['natnet_data'], multicast_group=group,
            truth_log=self.o.run_dir / 'truth' / ('state.csv' if heading == 1 else
                                                  'state_turned.csv'),
            pulley_masses=self.o.pulley_masses if heading == 1 else (), heading=heading)
        self.sup.start_process(rig)
        self.sup.wait_ready(rig, 120, 'starting the truth board')
        self._progress(f'  EV3 brick on tcp 127.0.0.1:{self.ports["ev3"]}, Motive on udp '
                       f'127.0.0.1:{self.ports["natnet_command"]} (multicast {group}:'
                       f'{self.ports["natnet_data"]})')
        hw = truth.hardware
        driver = processes.motor_driver_ev3(
            namespace=NAMESPACE, transport='tcp', host='127.0.0.1', port=self.ports['ev3'],
            extra={'stall_torque': float(hw.motor_stall_torque),
                   'no_load_speed': float(hw.motor_no_load_speed), 'max_torque': 0.4,
                   'rate': 100.0})
        mocap = processes.mocap(
            namespace=NAMESPACE, server_address='127.0.0.1', local_address='127.0.0.1',
            command_port=self.ports['natnet_command'], data_port=self.ports['natnet_data'],
            multicast=True, multicast_group=group)
        self._start_driver_and_mocap(driver, mocap, 'the EV3 emulator', 'the NatNet emulator')

    def _start_driver_and_mocap(self, driver: processes.Process, mocap: processes.Process,
                                brick: str, motive: str) -> None:
        """Start motor_driver_node and mocap_node; wait until the graph shows both ready
        (``brick``, ``motive``: what they connect to, for the messages)."""
        self.sup.start_process(driver)
        self.sup.start_process(mocap)
        self.sup.wait_ready(driver, 60, f'connecting motor_driver_node to {brick}')
        self.sup.wait_ready(mocap, 60, f'connecting mocap_node to {motive}')
        self._progress('  motor_driver_node and mocap_node active, crank state and board pose '
                       'arriving')

    def _profile_file(self, name: str, source: Path) -> tuple[Path, TorqueProfile]:
        profile = TorqueProfile.from_file(source).scaled(self.o.time_scale)
        import yaml
        path = self.o.run_dir / 'experiments' / f'{name}.yaml'
        path.parent.mkdir(parents=True, exist_ok=True)
        times, values = profile.as_lists()
        path.write_text(f'# {name} run: {source} with times x {self.o.time_scale:g}\n' +
                        yaml.safe_dump({'/**': {'ros__parameters': {
                            'torque_profile_times': times, 'torque_profile_values': values,
                            'duration': profile.duration}}}, sort_keys=False))
        return path, profile

    def run_experiment(self, name: str, source: Path) -> Path:
        """Record one experiment: recorder, then the profile; returns the closed bag."""
        params_file, profile = self._profile_file(name, source)
        bag, recorder = self._start_recorder(name, f'the recorder of the {name} run')
        started: dict[str, float] = {}
        last = [0.0]

        def show(child: Child) -> None:       # progress only: from the child's start
            now = self.clock()
            started.setdefault('start', now + self.o.settle)
            if now >= started['start'] and now - last[0] > 2.0:
                last[0] = now
                self._progress(f'  {name} run {min(now - started["start"], profile.duration):5.1f}'
                               f' / {profile.duration:.1f} s')

        experiment = processes.torque_profile(name, params_file, namespace=NAMESPACE,
                                              wait_for_subscribers=2,
                                              start_delay=float(self.o.settle))
        self.sup.run_process(experiment, timeout=profile.duration + 90.0,
                             context=f'running the {name} experiment', on_wait=show)
        self.sup.watch(0.5, f'recording the end of the {name} run')
        self._stop_recorder(recorder, name, bag, f'experiment {name}')
        from kf_board_ros.lab.compare import run_data
        exp = self._read_bag(bag, f'the {name} recording')
        counts = {k: len(exp.series(k)) for k in ('board/pose', 'slider/pose', 'joint_states',
                                                    'motor/torque_command')}
        empty = [k for k, n in counts.items() if n == 0]
        if empty:
            raise StageError(f'the {name} recording {bag} has no messages on '
                             f'{", ".join(NAMESPACE + "/" + k for k in empty)}')
        data = run_data(exp, f'{name} recording')
        self._progress(f'  {name} bag {bag}: ' + ', '.join(f'{k} {n}' for k, n in counts.items())
                       + f'; board moved {data.x_board[-1] * 1e3:.1f} mm')
        self.result.bags[name] = bag
        return bag

    def stage_experiments(self) -> None:
        """Stage 3: the identification run, then the held-out validation run."""
        t = self._begin('experiments (recorded): identification run, held-out validation run')
        self.run_experiment('identification', self.o.experiment)
        self.run_experiment('validation', self.o.validation)
        self._end('experiments', t)

    def stage_calibration(self) -> None:
        """Stage 4: pulley calibration takes (paper Eq. 20-21): the crank locked, each hanging
        mass pulls the board along +x while the recorder takes board/pose. They fix the inertial
        mass M + m + wheels, which the weighed mass alone does not (wheel inertia)."""
        t = self._begin('calibration: pulley takes (crank locked, a hanging mass pulls the board)')
        for i, mass in enumerate(self.o.pulley_masses, start=1):
            for attempt in range(1, PULLEY_ATTEMPTS + 1):
                name = f'pulley_{i}' if attempt == 1 else f'pulley_{i}_repeat{attempt - 1}'
                # the first attempt takes the next mass, a repeat the same one again
                signum = signal.SIGUSR1 if attempt == 1 else signal.SIGUSR2
                bag, summary = self._pulley_take(i, mass, name, signum)
                issue = pulley_take_issue(summary)
                if issue is None:
                    break
                problem = issue.problem
                if not issue.stream_gap or attempt == PULLEY_ATTEMPTS:
                    raise StageError(f'pulley take {i} ({mass:g} kg, {bag}): {problem}')
                # a gap in the recording (a busy machine), not the board: as an experimenter
                # would, repeat the take; the spoilt bag stays where it is
                self._progress(f'  pulley take {i}: {problem}; repeating it '
                               f'({attempt}/{PULLEY_ATTEMPTS - 1})')
            self.result.takes.append((bag, mass))
            self._progress(f'  pulley take {i}: {mass * 1e3:.0f} g, {bag}: {summary.describe()}')
        self._end('calibration', t)

    def _pulley_take(self, i: int, mass: float, name: str, signum: int
                     ) -> tuple[Path, StreamSummary]:
        """Record one pulley take into RUN/bags/NAME (``signum`` asks the truth board for the
        next mass or the last one again); returns the bag and its board stream's summary."""
        bag, recorder = self._start_recorder(name, f'the recorder of pulley take {i}')
        motion = self.sup.probe.watch_motion(f'{NAMESPACE}/board/pose')
        try:
            self.sup.watch(0.5, f'recording the rest before pulley take {i}',
                           until=self.sup.probe.poll)
            self.sup.children['truth_board'].signal_group(signum)
            # the take is over when the poses show the board pulled and at rest again (as
            # an experimenter judges it); a board that never moves is named by the checks
            # after the wait
            self.sup.watch(20.0, f'pulley take {i} ({mass:g} kg)',
                           until=lambda: self.sup.probe.poll(0.02) or motion.settled())
        finally:
            motion.close()
        self.sup.watch(0.3, f'recording the end of pulley take {i}')
        self._stop_recorder(recorder, name, bag, f'pulley take {i}')
        poses = self._read_bag(bag, f'pulley take {i}').series('board/pose')
        return bag, summarize_stream(poses.stamp, poses.position[:, 0])

    def _start_recorder(self, name: str, role: str, topics: tuple[str, ...] = (),
                        wait_for: tuple[str, ...] = ('board/pose', 'joint_states')
                        ) -> tuple[Path, str]:
        """Start a recorder of the plant topics (and ``topics``) into RUN/bags/NAME; returns
        (bag, child name) once the graph shows it subscribing each of ``wait_for``.

        A new recorder's subscriptions match their publishers one by one after discovery
        (seconds on a loaded machine): without the wait, a run could start before the board
        pose was recorded (validation bags with 662 instead of ~1090 board poses, the first
        3.5 s missing)."""
        bag = self.o.run_dir / 'bags' / name
        bag.parent.mkdir(parents=True, exist_ok=True)
        proc = processes.recorder(name, bag, plant_namespace=NAMESPACE,
                                  topics=topics or (), wait_for=wait_for)
        proc = dataclasses.replace(proc, role=role)
        self.sup.start_process(proc)
        self.sup.wait_ready(proc, 60, f'starting the {name} recorder')
        return bag, proc.name

    def _stop_recorder(self, recorder: str, name: str, bag: Path, stage: str) -> None:
        """Stop a recorder; StageError unless it exited cleanly and closed its bag."""
        code = self.sup.stop(recorder)
        if code not in (0, None):
            raise StageError(f'the {name} recorder exited with {code}; last output:\n' +
                             '\n'.join(self.sup.children[recorder].last_lines()))
        self._need(bag / 'metadata.yaml', stage)

    def _read_bag(self, bag: Path, what: str):
        from kf_board_ros.bag.errors import BagError
        from kf_board_ros.bag.reader import read_experiment
        try:
            return read_experiment(bag, NAMESPACE)
        except BagError as err:
            raise StageError(f'{what} ({bag}) cannot be read: {err}') from err

    def _calibration_args(self) -> list[Any]:
        out: list[Any] = []
        for bag, mass in self.result.takes:
            out += ['--calibration', f'{bag}:{mass!r}']
        return out

    def stop_lab(self) -> None:
        """The hardware is no longer needed: stop the nodes, then the truth board."""
        self.sup.check('finishing the experiments')
        for name in ('mocap_node', 'motor_driver_node', 'truth_board'):
            if name in self.sup.children:
                self.sup.stop(name)
        self._progress('  lab hardware stopped')

    def _weighed_mass(self) -> float:
        truth = self.result.truth
        assert truth is not None
        return round(truth.params.M + truth.params.m, 4)      # a kitchen scale: 0.1 g

    def known_params(self) -> Path:
        """The known constants and starting values for identify and doctor: the twin's file,
        rewritten with mu_s left out when it equals mu (``mu_s: 0.08`` beside ``mu: 0.08``
        means "no static excess", but a tool that fits mu would keep mu_s = 0.08 fixed)."""
        from kf_board_ros.model.params import load_params, to_ros_yaml
        params = load_params(self.o.twin_params)
        if params.mu_s is None or params.mu_s != params.mu:
            return self.o.twin_params
        path = self.o.run_dir / 'known_params.yaml'
        if not path.exists():
            text = to_ros_yaml(params.replace(mu_s=None), header=(
                f'{self.o.twin_params} without mu_s (= mu): the known constants and starting '
                'values of identify and doctor'))
            path.write_text('\n'.join(line for line in text.splitlines()
                                      if not line.strip().startswith('mu_s:')) + '\n')
        return path

    def stage_identify(self) -> None:
        """Stage 4: identify on the identification bag."""
        t = self._begin('identify (M, m, u, mu) on the identification run')
        out = self.o.run_dir / 'identify'
        bag = self.result.bags['identification']
        self._run_tool('identify', 'kf_board_ros.ident.cli', [
            bag, '--total-mass', repr(self._weighed_mass()), '--params', self.known_params(),
            *self._calibration_args(), '--command-at-effort', '--out', out],
            self.o.identify_timeout)
        self.result.identified_yaml = self._need(out / 'identified.yaml', 'identify')
        report = self._need(out / 'report.json', 'identify')
        self.result.identify_report = json.loads(report.read_text())
        p = self.result.identify_report.get('params', {})
        self._progress('  identified ' + ', '.join(f'{k} = {p[k]:.4g}' for k in
                                                   ('M', 'm', 'u', 'mu') if k in p))
        self._end('identify', t)

    def stage_doctor(self) -> None:
        """Stage 5: the doctor on the identification bag; the extended twin's params file."""
        t = self._begin('doctor (what does the twin get wrong?) on the identification run')
        out = self.o.run_dir / 'doctor'
        bag = self.result.bags['identification']
        report = self._doctor([bag], out)
        wanted = separating_takes(report) if self.o.separating_takes else []
        if 'turned' in wanted:
            self._progress('  doctor: floor_slope and direction_dependent_friction not told '
                           'apart by this take: recording the board turned around')
            self.result.doctor_one_take = report
            one = self.o.run_dir / 'doctor_one_take'
            if one.exists():
                shutil.rmtree(one)
            out.rename(one)
            self._start_lab(heading=-1)
            self.run_experiment('turned', self.o.experiment)
            self.stop_lab()
            report = self._doctor([bag, self.result.bags['turned']], out)
            self._progress(f'  doctor on both takes: cause {report.get("cause")!r} (one take: '
                           f'{self.result.doctor_one_take.get("cause")!r}, tied with '
                           f'{self.result.doctor_one_take.get("equally_explained_by")})')
        self.result.doctor_report = report
        why = extension_rejected(report)
        self.result.extended_yaml = self._write_extended(report if why is None else {})
        self._progress(f'  doctor: cause {report.get("cause")!r}, gain '
                       f'{_fmt(report.get("gain"))} (its own held-out split); extended twin: '
                       + ("the doctor's extension" if why is None else
                          f'the identified model ({why})'))
        self._end('doctor', t)

    def _doctor(self, bags: list[Path], out: Path) -> dict[str, Any]:
        """The doctor on ``bags`` (one take, or several jointly) -> ``out``; its report."""
        self._run_tool('doctor', 'kf_board_ros.doctor.cli', [
            *bags, '--total-mass', repr(self._weighed_mass()), '--params', self.known_params(),
            *self._calibration_args(), '--command-at-effort', '--out', out],
            self.o.doctor_timeout)
        return json.loads(self._need(out / 'report.json', 'doctor').read_text())

    def _run_tool(self, name: str, module: str, args: list[Any], timeout: float) -> None:
        last = [self.clock()]

        def show(child: Child) -> None:
            if self.clock() - last[0] > 10.0:
                last[0] = self.clock()
                lines = child.last_lines(1)
                self._progress(f'  {name} running ... {lines[0][:100] if lines else ""}')
        self.sup.run(name, module, [str(a) for a in args], timeout=timeout,
                     context=f'running {name}', on_wait=show)

    def _write_extended(self, report: dict[str, Any]) -> Path:
        """The extended twin's parameters file: the doctor's DIR/extended.yaml when it wrote
        one, else identified.yaml + the report's extended params -> RUN/doctor/extended.yaml."""
        from kf_board_ros.model.errors import ParameterError
        from kf_board_ros.model.params import field_names, load_params, to_ros_yaml
        if not report.get('extended'):
            # no effect named: the twin after identification is the identified base model
            assert self.result.identified_yaml is not None
            return self.result.identified_yaml
        path = self.o.run_dir / 'doctor' / 'extended.yaml'
        if path.exists():
            try:
                load_params(path)
                return path
            except ParameterError as err:
                raise StageError(f'the doctor wrote an unusable {path}: {err}') from err
        assert self.result.identified_yaml is not None
        base = load_params(self.result.identified_yaml)
        extended = report.get('extended') or {}
        names = set(field_names())
        changes = {k: v for k, v in (extended.get('params') or {}).items()
                   if k in names and k not in ('torque',)}
        if 'u' in (extended.get('params') or {}) and 'torque' in names:
            changes['torque'] = extended['params']['u']
        params = base
        if changes:
            if 'mu' in changes and 'mu_s' not in changes and base.mu_s is not None \
                    and base.mu_s < changes['mu']:
                changes['mu_s'] = None
            params = base.replace(**changes)
        path.write_text(to_ros_yaml(params, header=(
            f"identified parameters + the doctor's extended model (effect "
            f'{extended.get("effect")!r})')))
        return path

    def twin_params(self) -> dict[str, Any]:
        """BoardParams of the three twins."""
        from kf_board_ros.model.params import load_params
        assert self.result.identified_yaml is not None and self.result.extended_yaml is not None
        return {'before': load_params(self.o.twin_params),
                'identified': load_params(self.result.identified_yaml),
                'extended': load_params(self.result.extended_yaml)}

    def stage_score(self) -> None:
        """Held-out score: each twin's open-loop prediction of the validation run."""
        t = self._begin('held-out score: the twins predict the validation run (offline)')
        from kf_board_ros.lab.compare import predict, run_data
        data = run_data(self._read_bag(self.result.bags['validation'], 'the validation recording'),
                        'validation')
        self.predictions = {}
        for name, params in self.twin_params().items():
            pred = predict(params, data)
            self.predictions[name] = pred
            self.result.scores[name] = pred.rmse
            self.result.cycle_scores[name] = pred.rmse_cycle
        self.validation_data = data
        s = self.result.scores
        self._progress('  held-out RMSE of board x: ' + ', '.join(
            f'{k} {v * 1e3:.2f} mm' for k, v in s.items()) + '; cycle-averaged: ' + ', '.join(
            f'{k} {v * 1e3:.2f} mm' for k, v in self.result.cycle_scores.items()))
        self._end('score', t)

    def stage_replay(self) -> None:
        """Stage 6: the replayed validation run beside the three twins (sim_node), recorded."""
        t = self._begin('twins (sim_node: before, identified, extended) beside the replayed '
                        'validation run')
        import numpy as np
        bag = self.result.bags['validation']
        theta0 = float(np.interp(0.0, self.validation_data.t_crank, self.validation_data.theta))
        files = {'before': self.o.twin_params, 'identified': self.result.identified_yaml,
                 'extended': self.result.extended_yaml}
        twins = [processes.sim_node(
            name=f'twin_{name}', namespace=f'/twin/{name}', params_file=files[name],
            parameters={'torque': 0.0, 'theta_0': theta0, 'rate': 120.0},
            remaps={'motor/applied_torque': f'{NAMESPACE}/motor/torque_command'},
            role=f'the {name} twin') for name in TWINS]
        for twin in twins:
            self.sup.start_process(twin)
        topics = tuple(f'/twin/{n}/board/pose' for n in TWINS)
        for twin in twins:
            self.sup.wait_ready(twin, 60, f'starting the {twin.name}')
        # (the replayer publishes the plant topics only later: the twins' poses are waited for)
        out, _ = self._start_recorder('replay', 'the recorder of the replay', topics, topics)
        self.sup.run_process(processes.replayer(bag, restamp=True, delay=2.0),
                             timeout=self.validation_data.duration + 120.0,
                             context='replaying the validation run')
        self.sup.watch(0.5, 'recording the end of the replay')
        self.sup.stop('recorder_replay')
        for name in TWINS:
            self.sup.stop(f'twin_{name}')
        self._need(out / 'metadata.yaml', 'replay')
        self.result.bags['replay'] = out
        from kf_board_ros.lab.report import live_scores
        self.result.live_scores = live_scores(out, NAMESPACE, TWINS)
        self._progress('  live (ROS) RMSE of board x beside the replay: ' + ', '.join(
            f'{k} {v * 1e3:.2f} mm' for k, v in self.result.live_scores.items()))
        self._end('replay', t)


#: the pair a take with the board turned around separates (a floor slope turns with the
#: floor, a friction asymmetry with the board)
HEADING_PAIR = frozenset({'floor_slope', 'direction_dependent_friction'})


def separating_takes(report: dict[str, Any]) -> list[str]:
    """The takes the lab can record that separate what the doctor's report left tied or
    confounded: ``'turned'`` (the board turned around) when floor_slope and
    direction_dependent_friction are the cause and a tie, or one of them is confounded or
    their separating experiment (the board turned around) is recommended, unless the report
    already comes from takes with both headings. Empty: nothing to record."""
    if not report or not report.get('discrepancy_detected'):
        return []
    if {t.get('heading') for t in report.get('takes') or []} >= {1, -1}:
        return []
    named = {report.get('cause')} | set(report.get('equally_explained_by') or [])
    confounded = {c.get('effect') for c in report.get('confounded') or []}
    advised = any('turned around' in str(r.get('experiment', ''))
                  for r in report.get('recommendations') or [])
    if HEADING_PAIR <= named or (HEADING_PAIR & (named | confounded) and advised):
        return ['turned']
    return []


def extension_rejected(report: dict[str, Any]) -> str | None:
    """Why the doctor's extension must not become the extended twin (None: adopt it).

    The doctor's held-out rule: a named cause whose refit predicts the held-out tail better
    beyond noise on at least one channel and worse beyond noise on none (its ranking entry's
    ``heldout_credible``), with a significant BIC gain. The lab checks the report instead of
    trusting ``extended``: an extension the rule did not pass (or one it could not check)
    stays out of the twin."""
    ext = report.get('extended')
    if not ext:
        return 'no effect named'
    cause = report.get('cause')
    if not report.get('discrepancy_detected') or cause in (None, 'unexplained') or \
            ext.get('effect') != cause:
        return f'the report names no cause for its extension ({cause!r})'
    # the named law's own entry (both motor laws are ranked as motor_torque_speed)
    cand = ext.get('candidate', cause)
    entry = next((r for r in report.get('ranking') or []
                  if r.get('candidate', r.get('effect')) == cand), None)
    if entry is None or entry.get('heldout_credible') is not True:
        return f'{cause} did not pass the held-out rule'
    if not (isinstance(entry.get('delta_bic'), (int, float)) and entry['delta_bic'] < -10.0):
        return f'{cause} has no significant BIC gain'
    return None


def _fmt(value: Any) -> str:
    if isinstance(value, (int, float)) and math.isfinite(value):
        return f'{value:.3f}'
    return str(value)
