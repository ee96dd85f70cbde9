"""The embedded generated room: a ray-cast indoor scene with exact poses and depth.

``make_scene(out, seed)`` writes it as a canonical scene (``gsplatloc make-scene``).
"""
from __future__ import annotations

from .generate import (  # noqa: F401
    GeneratedScene, SyntheticConfig, generate, layout, make_scene, room_of_scene, trajectory,
    write_generated)
from .room import Box, Room, make_room, render_view  # noqa: F401
from .textures import TEXTURES  # noqa: F401
