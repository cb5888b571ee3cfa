"""Depth metrics against hand-computed answers."""

import numpy as np

from sfm_densify.metrics import depth_metrics


def test_depth_metrics_known_answer():
    # 10 ground-truth pixels at 2.0 m: 4 exact, 2 off by 1% too far, 1 off by 3%, 1 off
    # by a factor 1.5 too near, 2 without a prediction; one prediction where GT is empty
    gt = np.array([2.0] * 10 + [0.0])
    pred = np.array([2.0] * 4 + [2.02] * 2 + [2.06, 2.0 / 1.5, 0.0, 0.0, 5.0])
    m = depth_metrics(pred, gt)
    rel = (2 * 0.01 + 0.03 + (2.0 - 2.0 / 1.5) / 2.0) / 8
    assert m["n"] == 8
    assert abs(m["rel"] - rel) < 1e-12
    assert abs(m["delta1"] - 7 / 8) < 1e-12
    assert abs(m["coverage"] - 8 / 10) < 1e-12
    # within 2%: the 4 exact and the 2 at 1%, out of all 10 GT pixels (missing ones count)
    assert abs(m["within_2pct"] - 6 / 10) < 1e-12


def test_depth_metrics_without_prediction():
    m = depth_metrics(np.zeros((4, 4)), np.full((4, 4), 3.0))
    assert m["n"] == 0 and m["coverage"] == 0.0 and m["within_2pct"] == 0.0
