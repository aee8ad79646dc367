"""Which frame nerfstudio's viewer is asking for, seen from inside the model: a moving preview or the resting frame.

nerfstudio's viewer (1.1.5) renders each client's frames in that client's ``RenderStateMachine``, a
``threading.Thread`` whose ``state`` is ``"low_move"`` while the camera moves, ``"low_static"`` for the one small
frame after it stops, and ``"high"`` for the full-resolution frame that follows. The small frames are sized to
the rays per second the viewer measured (a 30 frames/s target) and are replaced a moment later; the ``high`` frame
is what the user looks at. Both call ``model.get_outputs_for_camera`` the same way, so the model learns which it is
rendering from the calling thread: :func:`current_viewer_frame`.

The same thread installs a line tracer around each frame (nerfstudio's ``SetTrace(check_interrupt)``): a Python
call on every line executed, so that a resting frame can be abandoned as soon as the camera moves again.
:func:`interrupts_between_chunks` takes that tracer off for the frame and keeps its purpose: the model calls
:func:`check_interrupt` before each chunk of rays, which runs the same ``check_interrupt`` once.

Contract: outside a viewer render thread (``ns-render``, ``ns-eval``, ``ns-export``, training, tests) the answer is
None, and the model renders exactly. Where it breaks: it reads attributes of nerfstudio's viewer (``state``,
``viewer.control_panel.output_render``, ``split``, ``split_output_render``) that are not a public API; if a
nerfstudio version renames them, the answer is None (every frame exact), never an error.
"""

from __future__ import annotations

import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, FrozenSet, Iterator, Optional

_CHUNK_CHECK = threading.local()  # .check: the render thread's check_interrupt while a frame renders untraced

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


def set_preview_frame_rate(fps: float) -> None:
    """Make the calling thread, if it is a viewer render thread, size its moving previews for ``fps`` frames/s.

    nerfstudio's ``RenderStateMachine`` renders a moving frame ``sqrt(rays_per_s / target_fps / aspect)`` pixels high
    (``_calculate_image_res``, with the rays/s it averaged over past frames) and sets ``target_fps = 30`` in its
    ``__init__``, with no option for it. A no-op on any other thread, or on a render thread without that attribute
    (another nerfstudio version: the preview then keeps nerfstudio's own size)."""
    thread, cls = threading.current_thread(), _render_thread_class()
    if cls is not None and isinstance(thread, cls) and hasattr(thread, "target_fps"):
        thread.target_fps = fps


def _render_threads_tracer() -> Optional[Callable]:
    """The calling thread's trace function if it is its own ``RenderStateMachine.check_interrupt`` (the viewer's
    interrupt tracer), else None: a debugger's or a coverage tool's tracer is never taken off."""
    thread, cls, tracer = threading.current_thread(), _render_thread_class(), sys.gettrace()
    if cls is None or not isinstance(thread, cls) or tracer is None:
        return None
    is_own = getattr(tracer, "__self__", None) is thread and getattr(tracer, "__func__", None) is getattr(
        cls, "check_interrupt", None
    )
    return tracer if is_own else None


@contextmanager
def interrupts_between_chunks() -> Iterator[bool]:
    """Within the block, the viewer's per-line interrupt tracer is off on this thread and :func:`check_interrupt`
    runs it once instead; yields whether it did. Outside a render thread, or under another tracer, nothing changes
    (yields False). The tracer is restored on exit, also when an interrupt raises.

    Why: the tracer calls a Python function on every line of every function the frame runs (the model's, torch's
    Python layers, nerfstudio's): a cost per line, not per ray, of a few percent of a frame (measured in
    ``docs/after_training.md``, Viewer). What it costs: a frame is abandoned at the next chunk
    (``eval_num_rays_per_chunk`` rays, ~0.15 s of a 200x200 frame on 2 cores) instead of the next line. A request
    made during the last chunk is seen by the tracer on nerfstudio's next line after the frame, as before.
    """
    tracer = _render_threads_tracer()
    if tracer is None:
        yield False
        return
    try:
        sys.settrace(None)  # no trace events on this thread until the restore, in any frame
        _CHUNK_CHECK.check = tracer
        yield True
    finally:
        _CHUNK_CHECK.check = None
        sys.settrace(tracer)


def check_interrupt() -> None:
    """Inside :func:`interrupts_between_chunks` on a render thread: nerfstudio's ``check_interrupt`` once, which
    raises its ``IOChangeException`` (and clears the flag) if the viewer asked to abandon this frame. Elsewhere a
    no-op."""
    check = getattr(_CHUNK_CHECK, "check", None)
    if check is not None:
        check(None, "line", None)
