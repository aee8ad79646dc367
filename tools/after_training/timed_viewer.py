"""``ns-viewer`` (or ``ns-train``'s viewer) with a log of every frame it renders, for ``viewer_check.py`` (the
browser test).

Runs nerfstudio's own ``ns-viewer`` entry point (same arguments) with three hooks, none of which changes what the
viewer draws:

- every frame the viewer renders appends one JSON line to ``$VIEWER_FRAME_LOG``: the render state
  (``low_move`` while the camera moves, ``high`` once it rests), the image size, the seconds spent in the model
  (``render_s``) and in colour-mapping plus JPEG encoding (``send_s``), and the output names the model returned;
- the last ``high`` frame's RGB is saved beside the log (``last_high_rgb.npy``, float32 ``[H, W, 3]``);
- a browser that connects is put on the first eval camera (its pose and vertical field of view), as clicking a
  camera frustum in the viewer does, and the log's first line names that camera's image file, so the screenshot
  can be compared with the photo.

Usage: ``VIEWER_FRAME_LOG=frames.jsonl python tools/after_training/timed_viewer.py --load-config CFG
--viewer.websocket-port 7007``; with ``train`` first (``timed_viewer.py train poro-nerfacto --vis viewer ...``) it
runs nerfstudio's ``ns-train`` entry point instead, with the same hooks on the training run's viewer.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import viser.transforms as vtf
from nerfstudio.scripts.viewer import run_viewer
from nerfstudio.viewer import render_state_machine, viewer

LOG = Path(os.environ["VIEWER_FRAME_LOG"])
_render_img = render_state_machine.RenderStateMachine._render_img
_send_output = render_state_machine.RenderStateMachine._send_output_to_viewer
_handle_new_client = viewer.Viewer.handle_new_client


def _log(record: dict) -> None:
    with LOG.open("a") as f:
        f.write(json.dumps(record) + "\n")


def render_img(self, camera_state):
    t0 = time.perf_counter()
    outputs = _render_img(self, camera_state)
    self._frame = {"state": self.state, "render_s": time.perf_counter() - t0}
    return outputs


def send_output(self, outputs, static_render=True):
    t0 = time.perf_counter()
    _send_output(self, outputs, static_render)
    frame = getattr(self, "_frame", {})
    rgb = outputs["rgb"]
    frame.update(
        send_s=time.perf_counter() - t0,
        height=int(rgb.shape[0]),
        width=int(rgb.shape[1]),
        output=self.viewer.control_panel.output_render,
        outputs=sorted(outputs),
        wall=time.time(),
    )
    if frame.get("state") == "high" and frame["output"] == "rgb":
        partial = LOG.parent / "last_high_rgb.partial.npy"  # then renamed: a reader never sees half a file
        np.save(partial, rgb.float().cpu().numpy())
        os.replace(partial, LOG.parent / "last_high_rgb.npy")
    _log(frame)


def handle_new_client(self, client) -> None:
    _handle_new_client(self, client)
    dataset = self.pipeline.datamanager.eval_dataset
    camera = dataset.cameras[0]
    c2w = camera.camera_to_worlds.cpu().numpy()
    fov = 2 * math.atan(float(camera.cy) / float(camera.fy))  # viser's fov is vertical, as nerfstudio's get_camera
    with client.atomic():
        client.camera.fov = fov
        client.camera.wxyz = (vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)).wxyz
        client.camera.position = c2w[:3, 3] * viewer.VISER_NERFSTUDIO_SCALE_RATIO
    _log({"camera_image": str(Path(dataset.image_filenames[0]).absolute()), "fov": fov, "c2w": c2w.tolist()})


render_state_machine.RenderStateMachine._render_img = render_img
render_state_machine.RenderStateMachine._send_output_to_viewer = send_output
viewer.Viewer.handle_new_client = handle_new_client

if __name__ == "__main__":
    if sys.argv[1:2] == ["train"]:  # ns-train, its viewer hooked the same way
        from nerfstudio.scripts import train

        sys.argv = [sys.argv[0], *sys.argv[2:]]
        train.entrypoint()
    else:
        run_viewer.entrypoint()
