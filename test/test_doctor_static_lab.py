"""Issue 11.1 on data of the virtual lab's kind: static friction where stick phases dominate.

The lab's static-friction draw (seed 6714: mu_k 0.0954, mu_s 0.162 = 1.7 mu_k) on its
identification staircase (0.16 / 0.20 / 0.13 N m, 2 s each, the board at rest before and
after): the board stands still most of every cycle. The base fit keeps mu near mu_k and bends
its window states into the stick phases, so the static-friction refit starts of the strong
case (mu_k far below the base mu) all ended in other basins (costs 2.4e4-6.2e4 on the lab's
recording, the truth's own parameters 3.6e4) and the doctor answered ``unexplained``. The
refit must end at least as low as a fit started at the truth (the likelihood compared with
the truth's) and follow the rule.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kf_board_ros.bag.experiment import ScalarSeries
from kf_board_ros.doctor.doctor import diagnose
from kf_board_ros.ident.fit import default_free, fit
from kf_board_ros.ident.synthetic import synthesize
from kf_board_ros.model.params import BoardParams

START = BoardParams.paper_experiment()           # the lab's twin file (mu = 0.08)
TRUTH = START.replace(M=0.10267, m=0.054764, mu=0.095441, mu_s=0.161788)
PROFILE = (np.array([0.0, 0.61, 2.61, 4.61, 6.61]), np.array([0.0, 0.16, 0.20, 0.13, 0.0]))


#: [N m] sd of the applied torque's ripple about the command at the driver's 100 Hz (the lab's
#: EV3 driver compensates the back-EMF from an encoder speed quantised per tick: +-2.5 %)
RIPPLE = 0.002


def lab_like_run(rng: np.random.Generator):
    """The truth driven by the staircase with the driver's torque ripple (held per 10 ms),
    recorded with the nominal command log, as the lab's torque_profile_node publishes it."""
    grid = np.arange(0.0, 7.2, 0.01)
    nominal = PROFILE[1][np.searchsorted(PROFILE[0], grid, side='right') - 1]
    applied = np.where(nominal > 0, nominal + RIPPLE * rng.standard_normal(grid.size), 0.0)
    run = synthesize(TRUTH, 7.2, rng, torque=(grid, applied), t0=500.0)
    tc = np.union1d(np.arange(0.0, 7.2, 0.02), PROFILE[0])
    uc = PROFILE[1][np.searchsorted(PROFILE[0], tc, side='right') - 1]
    command = ScalarSeries.from_arrays(500.0 + tc, uc)
    return dataclasses.replace(run.experiment, torque_command=command)


@pytest.mark.slow
@pytest.mark.timeout(1500)   # ~150 s CPU; 942 s wall at load 19 hit 900
def test_lab_static_friction_with_torque_ripple_never_a_wrong_cause():
    """With the driver's torque ripple the truth's own parameters fit the recording far
    beyond noise (cost 3.1e4; the lab's recording: RSS/n = 30), as on the lab: the refit
    must still end at least as low as a fit started at the truth, and the answer follow the
    rule: static friction, or ``unexplained`` / a partial cause, never a wrong cause as the
    whole story (measured: refit cost 7.0e3 with mu_s at mu, ``unexplained``)."""
    experiment = lab_like_run(np.random.default_rng(6714))
    total = round(TRUTH.M + TRUTH.m, 4)
    d = diagnose(experiment, START, total_mass=total)
    refit = {rf.effect: rf for rf in d.refits}['static_friction']
    free = dict(default_free(d.train, START))
    free['mu_s'] = (0.0, 0.3)
    at_truth = fit(d.train, START, free=free, fixed_total_mass=total,
                   start={'M': TRUTH.M, 'm': TRUTH.m, 'mu': TRUTH.mu, 'mu_s': TRUTH.mu_s,
                          'torque_gain': 1.0},
                   sigma=d.inputs['sigma'], rtol=1e-7, warmup_window=None, window=1.5,
                   max_nfev=40)
    print(f'stick fraction {d.diagnostics.stick["measured_fraction"]:.2f}; refit cost '
          f'{refit.result.cost:.0f} (mu {refit.params.mu:.4f}, mu_s '
          f'{refit.params.mu_static:.4f}), from the truth {at_truth.cost:.0f}; cause {d.cause}, '
          f'remaining {d.remaining}')
    assert refit.result.cost <= 1.02 * at_truth.cost + 25.0, (refit.result.cost, at_truth.cost)
    assert d.cause in ('static_friction', 'unexplained') or d.remaining, (d.cause, d.reasons)
