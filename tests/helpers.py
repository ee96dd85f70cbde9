"""Settings and small assertions shared by the test modules (tests/ is on sys.path:
pytest puts the rootdir conftest's folder there, so ``from helpers import ...`` works
from every sub-folder)."""
from __future__ import annotations

# the session fixtures of conftest.py: a small but realistic setting, 256x192 images,
# XFeat targets at the same resolution
ROOM = dict(width=256, height=192, num_mapping=24, num_query=6)
# (the room is rendered with one fixed exposure: no per-view exposure model, as in the demo)
TRAIN = dict(iterations=400, render_side=256, feature_side=256, device="cpu", exposure=False)


def one_line_error(excinfo, *must_contain: str) -> str:
    """The message of a raised error: one line that names every given part."""
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    for s in must_contain:
        assert s in msg, f"{s!r} not in {msg!r}"
    return msg


def rotation_error_deg(R_a, R_b) -> float:
    """Angle of R_a R_b^T in degrees, exact near zero (the rotation vector of the nearest
    rotation, not an arccos of the trace, whose rounding floor on float32 poses is ~0.02 deg)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    M = np.asarray(R_a, dtype=np.float64) @ np.asarray(R_b, dtype=np.float64).T
    return float(np.degrees(Rotation.from_matrix(M).magnitude()))


def pose_errors(R, t, R_gt, t_gt) -> tuple[float, float]:
    """(camera-centre distance, rotation angle in degrees) of a world-to-camera pose."""
    import numpy as np

    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    C = -R.T @ t
    C_gt = -np.asarray(R_gt, dtype=np.float64).T @ np.asarray(t_gt, dtype=np.float64)
    return float(np.linalg.norm(C - C_gt)), rotation_error_deg(R, R_gt)
