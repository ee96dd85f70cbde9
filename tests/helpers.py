"""Settings and small assertions shared by the test modules (tests/ is on sys.path:
pytest puts the rootdir conftest's folder there, so ``from helpers import ...`` works
from every sub-folder)."""
from __future__ import annotations

# the session fixtures of conftest.py: a small but realistic setting, 256x192 images,
# XFeat targets at the same resolution
ROOM = dict(width=256, height=192, num_mapping=24, num_query=6)
# (the room is rendered with one fixed exposure: no per-view exposure model, as in the demo)
TRAIN = dict(iterations=400, render_side=256, feature_side=256, device="cpu", exposure=False)
# the arguments after OUT of the session's one ``gsplatloc make-scene`` run (conftest
# made_scene): those of docs/cli.md's example
MADE_SCENE_ARGS = ["--seed", "3"]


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


class LocalizeCache:
    """``localizer.localize`` results of scene query frames, memoised per (query, variant,
    prior) for tests that only read them (results are shared: never modify one). The
    session's ``room_localized`` (conftest.py) holds the session map's, seeded from one
    ``evaluate`` of every variant (``localize_variants`` gives each variant the pose that
    ``localize`` gives it alone)."""

    def __init__(self, localizer):
        self.localizer = localizer
        self._results: dict = {}

    @staticmethod
    def _key(frame, variant: str, prior) -> tuple:
        import numpy as np

        pose = None if prior is None else tuple(np.asarray(p, dtype=np.float64).tobytes() for p in prior)
        return frame.name, variant, pose

    def seed(self, frames, results: dict) -> None:
        """Take ``{variant: [result per frame]}`` (``evaluate(..., return_results=True)``)."""
        for variant, rs in results.items():
            for f, r in zip(frames, rs):
                self._results[self._key(f, variant, None)] = r

    def __call__(self, frame, variant: str = "base", prior=None):
        key = self._key(frame, variant, prior)
        if key not in self._results:
            self._results[key] = self.localizer.localize(frame.load_image(), frame.camera.K, variant=variant,
                                                         prior=prior, name=frame.name)
        return self._results[key]
