"""Metric conventions: camera centres, degrees, strict thresholds, failures as infinity."""
import math

import numpy as np

from gsplatloc.evaluation.metrics import median, pose_error, recall, summarize
from gsplatloc.geometry import rotation_from_axis_angle


def test_translation_uses_camera_centres_not_t_vectors():
    R_gt = rotation_from_axis_angle([0.0, 0.0, np.pi / 2])
    C = np.array([1.0, 2.0, 3.0])
    t_gt = -R_gt @ C
    # same centre, rotated by 10 degrees: the t vectors differ, the centres do not
    R_est = rotation_from_axis_angle([0.0, np.radians(10.0), 0.0]) @ R_gt
    t_est = -R_est @ C
    dt, dr = pose_error(R_est, t_est, R_gt, t_gt)
    assert np.linalg.norm(t_est - t_gt) > 0.3
    assert dt < 1e-12
    assert abs(dr - 10.0) < 1e-9


def test_centre_offset_and_failure():
    R = np.eye(3)
    dt, dr = pose_error(R, np.array([0.0, 0.03, 0.04]), R, np.zeros(3))
    assert abs(dt - 0.05) < 1e-12 and dr == 0.0
    assert pose_error(None, None, R, np.zeros(3)) == (math.inf, math.inf)
    assert pose_error(R, np.array([np.nan, 0, 0]), R, np.zeros(3)) == (math.inf, math.inf)


def test_strict_thresholds_and_infinite_failures():
    t = [5.0, 4.999, math.inf, 1.0]
    r = [1.0, 1.0, math.inf, 5.0]
    assert recall(t, r, 5.0, 5.0) == 0.25  # 5.0 is not < 5; 5deg is not < 5
    assert recall(t, r, 10.0, 5.0) == 0.5
    assert median([1.0, math.inf, math.inf]) == math.inf
    s = summarize(t, r)
    assert set(s["recall"]) == {"10cm_5deg", "5cm_5deg", "2cm_2deg", "1cm_1deg"}
    assert s["recall"]["1cm_1deg"] == 0.0
    assert math.isnan(median([]))
