"""Which frame nerfstudio's viewer is asking for, seen from inside the model: a moving preview or the resting frame.

nerfstudio's viewer (1.1.5) renders each client's frames in that client's ``RenderStateMachine``, a
``threading.Thread`` whose ``state`` is ``"low_move"`` while the camera moves, ``"low_static"`` for the one small
frame after it stops, and ``"high"`` for the full-resolution frame that follows. The small frames are sized to
the rays per second the viewer measured (a 30 frames/s target) and are replaced a moment later; the ``high`` frame
is what the user looks at. Both call ``model.get_outputs_for_camera`` the same way, so the model learns which it is
rendering from the calling thread: :func:`current_viewer_frame`.

Contract: outside a viewer render thread (``ns-render``, ``ns-eval``, ``ns-export``, training, tests) the answer is
None, and the model renders exactly. Where it breaks: it reads attributes of nerfstudio's viewer (``state``,
``viewer.control_panel.output_render``, ``split``, ``split_output_render``) that are not a public API; if a
nerfstudio version renames them, the answer is None (every frame exact), never an error.
"""

from __future__ import annotations

import sys
import threading
from dataclasses import dataclass
from typing import FrozenSet, Optional

MOVING_STATES = ("low_move", "low_static")
"""The viewer's low-resolution states: frames rendered while (or just after) the camera moves."""


@dataclass(frozen=True)
class ViewerFrame:
    """The viewer frame being rendered on this thread."""

    moving: bool
    """A low-resolution preview frame (:data:`MOVING_STATES`), soon replaced; False for the resting ``high`` frame."""
    shown: FrozenSet[str]
    """The outputs the viewer will display from this frame: "Output type", and the split view's when it is on."""


def _render_thread_class() -> Optional[type]:
    """nerfstudio's ``RenderStateMachine``, if its module is loaded: if it is not, no thread can be one of its threads
    (and ns-render, ns-eval and ns-export do not import the viewer for this check)."""
    return getattr(sys.modules.get("nerfstudio.viewer.render_state_machine"), "RenderStateMachine", None)


def current_viewer_frame() -> Optional[ViewerFrame]:
    """The frame the viewer is rendering on the calling thread, or None when the caller is not a viewer render
    thread (or its attributes are not the ones this module reads)."""
    thread, cls = threading.current_thread(), _render_thread_class()
    if cls is None or not isinstance(thread, cls):
        return None
    try:
        state = thread.state
        panel = thread.viewer.control_panel
        shown = {panel.output_render}
        if panel.split:
            shown.add(panel.split_output_render)
    except AttributeError:
        return None
    return ViewerFrame(moving=state in MOVING_STATES, shown=frozenset(shown))
