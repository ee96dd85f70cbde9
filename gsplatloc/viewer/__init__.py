"""Interactive 3D viewer of a map, its cameras and localization results (docs/viewer.md).

Built on `viser <https://viser.studio>`_, an optional extra (``pip install
'gsplatloc[viewer]'``). ``gsplatloc.viewer.splats`` and ``gsplatloc.viewer.poses`` are
plain numpy and import without it; :class:`Viewer` imports viser when it is first used::

    from gsplatloc.viewer import Viewer
    v = Viewer("MAP", scene="SCENE", poses={"base": "POSES.txt"}, report="REPORT.json", port=8080)
    v.add_estimate("query_0001.png", R, t, variant="live")   # live hook (thread-safe)
    v.close()
"""
from __future__ import annotations

from ..errors import GsplatlocError

#: the one line printed when viser is missing
INSTALL_HINT = "pip install 'gsplatloc[viewer]'"

__all__ = ["Viewer", "INSTALL_HINT", "require_viser"]


def require_viser():
    """The ``viser`` module, or a GsplatlocError naming the extra to install."""
    try:
        import viser
    except ImportError as e:
        raise GsplatlocError(f"the viewer needs viser ({e}); install it with: {INSTALL_HINT}") from None
    return viser


def __getattr__(name: str):
    if name == "Viewer":
        require_viser()
        from .app import Viewer

        return Viewer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
