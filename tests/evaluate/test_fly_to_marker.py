"""The fly-to-marker success rule (thesis 3.5.2) on hand-made error traces."""

import numpy as np

from lssm_cli.evaluate.protocols import PAIRS, success_window

DT = 0.072


def test_success_needs_three_seconds_inside_and_a_second_after():
    hold, tail = round(3.0 / DT), round(1.0 / DT)
    err = np.full(200, 0.5)
    err[50 : 50 + hold - 1] = 0.1  # one step short of 3 s
    err[100:] = 0.2
    assert success_window(err, None, DT) == 100
    assert success_window(err[: 100 + hold + tail - 1], None, DT) is None  # no second left to average
    err[120] = 0.31  # leaves the 30 cm region once: the window restarts after it
    assert success_window(err, None, DT) == 121


def test_with_yaw_the_orientation_must_hold_too():
    err = np.full(150, 0.1)
    yaw = np.full(150, 20.0)
    yaw[40:] = -10.0
    assert success_window(err, None, DT) == 0
    assert success_window(err, yaw, DT) == 40


def test_nine_fixed_pairs_inside_the_cage():
    assert len(PAIRS) == 9
    for (sx, sy, _), (gx, gy, gz, _) in PAIRS:
        assert max(abs(sx), abs(sy), abs(gx), abs(gy)) <= 1.2 and 0.3 <= gz <= 1.1
