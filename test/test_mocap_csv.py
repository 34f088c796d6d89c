"""Motive CSV takes: import (units, axes, occlusion, Parent row) and conversion to a bag."""
import io
import math

import numpy as np
import pytest

from kf_board_ros.mocap.csv_take import parse_start_time, read_motive_csv
from kf_board_ros.mocap.csv_to_bag import main as csv_to_bag_main
from kf_board_ros.mocap.errors import MotiveCsvError

S15, C15 = math.sin(math.radians(15)), math.cos(math.radians(15))

HEADER = ('Format Version,1.23,Take Name,kf_take_07,Take Notes,,Capture Frame Rate,120.000000,'
          'Export Frame Rate,120.000000,Capture Start Time,2023-06-02 12.09.45.344 PM,'
          'Capture Start Frame,246045,Total Frames in Take,4,Total Exported Frames,4,'
          'Rotation Type,Quaternion,Length Units,{units},Coordinate Space,Global')


def motive_take(units='Millimeters', scale=1000.0, parent=True, extra_rows=''):
    """A take as Motive exports it: a slider (yawed 30 deg about Motive y) and the board."""
    rows = [
        HEADER.format(units=units),
        '',
        ',Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,'
        'Rigid Body,Rigid Body Marker,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,'
        'Rigid Body,Rigid Body',
        ',Name,slider,slider,slider,slider,slider,slider,slider,slider,slider:Marker1,'
        'board,board,board,board,board,board,board',
        ',ID,2,2,2,2,2,2,2,2,2,1,1,1,1,1,1,1',
    ]
    if parent:
        rows.append(',Parent,,,,,,,,,slider,,,,,,,')
    rows += [
        ',,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,'
        'Position,Rotation,Rotation,Rotation,Rotation,Position,Position,Position',
        'Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,X,Y,Z,W,X,Y,Z',
    ]
    if extra_rows:
        rows.append(extra_rows)
    q = f'0.000000,{S15:.6f},0.000000,{C15:.6f}'

    def p(x, y, z):
        return f'{x * scale:.6f},{y * scale:.6f},{z * scale:.6f}'

    rows += [
        f'0,0.000000,{q},{p(0.10, 0.05, -0.02)},{0.0002 * scale:.6f},1,0,0,0,1,{p(0.01, 0, 0)}',
        f'1,0.008333,,,,,,,,,,0,0,0,1,{p(0.02, 0, 0)}',                 # slider occluded
        f'2,0.016667,{q},{p(0.11, 0.06, -0.02)},{0.0003 * scale:.6f},1,,,,,,,',  # board occluded
        f'3,0.025000,{q},{p(0.12, 0.07, -0.02)},,,0,0,0,1,{p(0.04, 0, 0)}',
    ]
    return '\n'.join(rows) + '\n'


@pytest.mark.parametrize('units, scale', [('Millimeters', 1000.0), ('Centimeters', 100.0),
                                          ('Meters', 1.0)])
def test_import_units_axes_occlusion(units, scale):
    take = read_motive_csv(io.StringIO(motive_take(units, scale)))
    assert take.take_name == 'kf_take_07' and take.frame_rate == 120.0
    assert take.start_time == pytest.approx(1685707785.344)
    assert sorted(take.bodies) == ['board', 'slider']
    slider = take.bodies['slider']
    assert slider.id == '2'
    assert list(slider.valid) == [True, False, True, True]
    # Motive Y-up (x, y, z) -> REP-103 (x, -z, y): height y=5 cm becomes z
    assert slider.positions[0] == pytest.approx([0.10, 0.02, 0.05], abs=1e-9)
    assert slider.positions[3] == pytest.approx([0.12, 0.02, 0.07], abs=1e-9)
    assert slider.orientations[0] == pytest.approx([0.0, 0.0, S15, C15], abs=1e-6)
    assert np.isnan(slider.positions[1]).all()
    assert slider.mean_error[0] == pytest.approx(0.0002) and np.isnan(slider.mean_error[3])
    board = take.bodies['board']
    assert list(board.valid) == [True, True, False, True]
    assert board.positions[:, 0][board.valid] == pytest.approx([0.01, 0.02, 0.04])
    samples = list(take.samples(start_time=100.0))
    assert len(samples) == 6
    assert [s.stamp for s in samples] == sorted(s.stamp for s in samples)
    assert samples[0].stamp == pytest.approx(100.0)
    assert {(s.name, s.frame) for s in samples if s.stamp == pytest.approx(100.008333)} == \
        {('board', 1)}


def test_header_row_located_by_content():
    """No Parent row, and an extra unknown row: the Frame,Time row is found anyway."""
    text = motive_take(parent=False).replace('\n,,Rotation', '\n,Extra,,,\n,,Rotation')
    take = read_motive_csv(io.StringIO(text))
    assert list(take.bodies['slider'].valid) == [True, False, True, True]


def test_z_up_export_is_unchanged():
    take = read_motive_csv(io.StringIO(motive_take('Meters', 1.0)), up_axis='z')
    assert take.bodies['slider'].positions[0] == pytest.approx([0.10, 0.05, -0.02])


@pytest.mark.parametrize('mutate, message', [
    (lambda t: t.replace('Format Version', 'Formt'), 'Format Version'),
    (lambda t: t.replace('Rotation Type,Quaternion', 'Rotation Type,XYZ'), 'Rotation Type'),
    (lambda t: t.replace('Length Units,Millimeters', 'Length Units,Inches'), 'Length Units'),
    (lambda t: t.replace('Coordinate Space,Global', 'Coordinate Space,Local'), 'Coordinate'),
    (lambda t: t.replace('Frame,Time (Seconds)', 'Frm,Tm'), 'Frame,Time'),
    (lambda t: t.replace('0,0.000000,', '0,zero,'), 'not a number'),
    (lambda t: t.replace('3,0.025000,', '3,0.001000,'), 'increasing'),
    (lambda t: t.replace(f'{C15:.6f}', '0.5', 1), 'quaternion'),
    (lambda t: t.replace(f'{C15:.6f}', 'nan', 1), 'non-finite'),
    (lambda t: t.replace('Rotation,Position,Position,Position,Mean', 'Rotation,Position,'
                         'Position,Other,Mean', 1), 'lacks'),
    (lambda t: t.split('Frame,Time')[0], 'Frame,Time'),
])
def test_malformed_takes_raise(mutate, message):
    with pytest.raises(MotiveCsvError, match=message):
        read_motive_csv(io.StringIO(mutate(motive_take())))


def test_start_time_formats():
    assert parse_start_time('2023-06-02 12.09.45.344 AM') == pytest.approx(1685664585.344)
    assert parse_start_time('garbage') is None


def read_bag(path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    out = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((t, msg, conn.msgtype))
    return out


def test_csv_to_bag_with_log(tmp_path):
    take_path = tmp_path / 'take.csv'
    take_path.write_text(motive_take())
    log_path = tmp_path / 'log.csv'
    log_path.write_text('t,theta,omega,torque\n0.0,0.0,1.0,0.18\n0.01,0.01,1.0,0.18\n'
                        '0.02,0.02,1.1,0.17\n')
    out = tmp_path / 'bag'
    assert csv_to_bag_main([str(take_path), str(out), '--log', str(log_path),
                            '--start-time', '1000.0']) == 0
    assert (out / 'metadata.yaml').exists() and list(out.glob('*.mcap'))
    topics = read_bag(out)
    assert sorted(topics) == ['/kf_board/board/pose', '/kf_board/joint_states',
                              '/kf_board/motor/torque_command', '/kf_board/slider/pose']
    slider = topics['/kf_board/slider/pose']
    assert len(slider) == 3 and len(topics['/kf_board/board/pose']) == 3
    t_ns, msg, msgtype = slider[0]
    assert msgtype == 'geometry_msgs/msg/PoseStamped'
    assert msg.header.frame_id == 'world'
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1000, 0) and t_ns == 1000 * 10**9
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == \
        pytest.approx((0.10, 0.02, 0.05))
    assert msg.pose.orientation.z == pytest.approx(S15, abs=1e-6)
    last = topics['/kf_board/board/pose'][-1][1]
    assert last.header.stamp.sec * 1e9 + last.header.stamp.nanosec == \
        pytest.approx(1000.025e9, abs=10)
    js = topics['/kf_board/joint_states']
    assert [m.name for _, m, _ in js] == [['crank']] * 3
    assert js[2][1].velocity[0] == pytest.approx(1.1) and js[2][1].effort[0] == pytest.approx(0.17)
    assert [m.data for _, m, _ in topics['/kf_board/motor/torque_command']] == \
        pytest.approx([0.18, 0.18, 0.17])
    # refuses to overwrite, and bad inputs give exit status 2 with a message
    assert csv_to_bag_main([str(take_path), str(out)]) == 2
    bad_log = tmp_path / 'bad.csv'
    bad_log.write_text('t,theta\n0,1\n')
    assert csv_to_bag_main([str(take_path), str(tmp_path / 'b2'), '--log', str(bad_log)]) == 2
    assert csv_to_bag_main([str(take_path), str(tmp_path / 'b3'), '--rigid-bodies',
                            'carriage:board/pose']) == 2
