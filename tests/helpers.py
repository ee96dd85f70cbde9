"""Settings and small assertions shared by the test modules (tests/ is on sys.path:
pytest puts the rootdir conftest's folder there, so ``from helpers import ...`` works
from every sub-folder)."""
from __future__ import annotations

# the session fixtures of conftest.py: a small but realistic setting, 256x192 images,
# XFeat targets at the same resolution
ROOM = dict(width=256, height=192, num_mapping=24, num_query=6)
TRAIN = dict(iterations=400, max_side=256, feature_max_side=256, device="cpu", checkpoint_every=0)


def one_line_error(excinfo, *must_contain: str) -> str:
    """The message of a raised error: one line that names every given part."""
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    for s in must_contain:
        assert s in msg, f"{s!r} not in {msg!r}"
    return msg
