"""The lab's stage checks name what was measured (issue 12.5: a gap in the mocap stream is not
"no pull recorded")."""
import numpy as np

from kf_board_ros.lab.checks import pulley_take_problem, summarize_stream


def _take(rate=120.0, seconds=2.0, gap=None, pull=0.1, seed=0):
    """Stamps and board x of a take: at rest, pulled (a parabola to ``pull`` m from 0.8 s to
    1.2 s), coasting; ``gap`` (start, end) [s] removes those frames; 0.2 mm noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate) + rng.normal(0, 1e-4, int(seconds * rate))
    s = np.clip((t - 0.8) / 0.4, 0.0, 1.0)
    x = 0.3 + pull * s ** 2 + rng.normal(0, 2e-4, t.size)
    if gap is not None:
        keep = (t < gap[0]) | (t > gap[1])
        t, x = t[keep], x[keep]
    return t, x


def test_a_complete_take_passes_and_is_described():
    summary = summarize_stream(*_take())
    assert pulley_take_problem(summary) is None
    assert summary.moved > 0.09 and abs(summary.interval - 1 / 120) < 1e-3
    assert '240 poses' in summary.describe() or 'poses over' in summary.describe()


def test_a_pull_inside_a_stream_gap_is_reported_as_the_gap():
    # the first run's failure: the pull fell into a 1.19 s gap, the board "moved 0.74 mm"
    t, x = _take(gap=(0.7, 1.89))
    summary = summarize_stream(t, x)
    problem = pulley_take_problem(summary)
    assert problem is not None and 'gap of 1.19 s' in problem and 'no pull' not in problem
    assert 't = 0.70 s' in problem or 't = 0.69 s' in problem


def test_a_board_that_did_not_move_in_a_complete_stream_says_so():
    problem = pulley_take_problem(summarize_stream(*_take(pull=0.0)))
    assert problem is not None and 'did not move' in problem and 'no gap' in problem


def test_too_few_poses_and_empty_streams():
    assert 'too few' in pulley_take_problem(summarize_stream(*_take(seconds=0.2)))
    empty = summarize_stream(np.array([]), np.array([]))
    assert empty.count == 0 and 'too few' in pulley_take_problem(empty)


def test_a_motion_is_settled_only_after_it_moved_and_stopped():
    from kf_board_ros.lab.checks import motion_settled
    t, x = _take()                       # rest, pull to 0.8-1.2 s, then held (0.2 mm noise)
    upto = lambda end: (t[t <= end], x[t <= end])   # noqa: E731
    assert not motion_settled(*upto(0.7))           # at rest, never moved
    assert not motion_settled(*upto(1.15))          # still being pulled
    assert motion_settled(*upto(1.6))               # pulled and still for > 0.3 s
    assert not motion_settled(*_take(pull=0.0))     # never moved: not a finished take
    assert not motion_settled([0.0, 0.1], [0.0, 1.0])


def test_a_gap_in_the_coast_is_harmless_one_in_the_pull_is_not():
    # 0.15 s gaps happen on a loaded machine: one in the coast (t = 1.5 s) passes
    t, x = _take(gap=(1.5, 1.65))
    assert pulley_take_problem(summarize_stream(t, x)) is None
    # one across the pull's onset (the board moves from 0.8 s) is named, with its time
    problem = pulley_take_problem(summarize_stream(*_take(gap=(0.85, 1.0))))
    assert problem is not None and 'during the pull' in problem and 'gap of 0.15 s' in problem


def test_only_a_stream_gap_makes_a_take_worth_repeating():
    """The lab repeats a pulley take the recording spoilt (a gap around the pull, or a pull
    lost in a gap), never one whose board did not move in a complete stream."""
    from kf_board_ros.lab.checks import stream_gap_spoilt
    spoilt = [_take(gap=(0.85, 1.0)), _take(gap=(0.7, 1.89))]
    fine_or_board = [_take(), _take(gap=(1.5, 1.65)), _take(pull=0.0), _take(seconds=0.2)]
    for t, x in spoilt:
        s = summarize_stream(t, x)
        assert pulley_take_problem(s) is not None and stream_gap_spoilt(s)
    for t, x in fine_or_board:
        assert not stream_gap_spoilt(summarize_stream(t, x))
    assert not stream_gap_spoilt(summarize_stream(np.array([]), np.array([])))
