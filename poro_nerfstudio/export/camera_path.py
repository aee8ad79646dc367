r"""Camera paths for ``ns-render camera-path``, made from a run's own cameras: an orbit, and nerfstudio's spiral.

``ns-render spiral`` fails in nerfstudio 1.1.5 for every method on the data parsers that give float64 poses
(``get_spiral_path`` -> ``viewmatrix``: ``torch.cross`` of a float32 and a float64 vector; docs/after_training.md).
This module writes the same spiral, or an orbit, as the camera-path JSON that nerfstudio's viewer exports, which
``ns-render camera-path`` renders with any method::

    python -m poro_nerfstudio.export.camera_path --load-config outputs/.../config.yml --output-path path.json --kind orbit
    ns-render camera-path --load-config outputs/.../config.yml --camera-path-filename path.json --output-path o.mp4

Poses are in the model's frame (after the data parser's transform), as the viewer writes them: ``camera_to_world``
is the 4x4 OpenGL-convention pose (the camera looks along its -z, y up), flattened row-major; ``fov`` is the
vertical field of view in degrees (nerfstudio turns it back into ``fy = (H / 2) / tan(fov / 2)``, and uses the same
focal length for x).

.. math::

    \text{orbit}: \quad p_k = f + h\,u + r\,(\cos\theta_k\, e_1 + \sin\theta_k\, e_2),
    \qquad z_k = \frac{p_k - f}{\lVert p_k - f \rVert}, \quad x_k = \frac{u \times z_k}{\lVert u \times z_k \rVert},
    \quad y_k = z_k \times x_k

with ``f`` the point nearest every training camera's optical axis (:func:`poro_nerfstudio.data.scene.focus_point`),
``u`` the cameras' mean up vector, ``r`` and ``h`` the cameras' mean distance from the axis ``f + s u`` and mean
height along it. Where it breaks: an orbit needs cameras around the subject (object captures); for forward-facing
captures (LLFF) use ``--kind spiral``, nerfstudio's small circle around the first eval camera.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Literal

import torch
import tyro
from jaxtyping import Float
from torch import Tensor

from poro_nerfstudio.data.scene import focus_point


def _normalize(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def look_at(positions: Float[Tensor, "n 3"], target: Float[Tensor, "3"], up: Float[Tensor, "3"]) -> Tensor:
    """OpenGL camera-to-world poses ``[n, 3, 4]`` at ``positions`` looking at ``target`` (``-z`` forward, ``y`` up)."""
    z = _normalize(positions - target)
    x = _normalize(torch.linalg.cross(up.expand_as(z), z))
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z, positions], dim=-1)


def orbit_poses(camera_to_worlds: Float[Tensor, "n 3 4"], steps: int) -> Float[Tensor, "steps 3 4"]:
    """``steps`` poses on a circle around the training cameras' focus point, at their mean radius and height."""
    c2w = camera_to_worlds.double()
    origins, axes = c2w[:, :, 3], -c2w[:, :, 2]
    centre, _ = focus_point(origins, axes)
    up = _normalize(c2w[:, :, 1].mean(dim=0))
    offsets = origins - centre
    height = (offsets @ up).mean()
    radial = offsets - (offsets @ up)[:, None] * up
    radius = radial.norm(dim=-1).mean()
    e1 = _normalize(radial[0])
    e2 = torch.linalg.cross(up, e1)
    theta = torch.arange(steps, dtype=torch.float64) * (2 * math.pi / steps)
    positions = centre + height * up + radius * (torch.cos(theta)[:, None] * e1 + torch.sin(theta)[:, None] * e2)
    return look_at(positions, centre, up).to(camera_to_worlds.dtype)


def spiral_poses(
    camera_to_world: Float[Tensor, "3 4"], focal: float, steps: int, radius: float, rots: int = 2, zrate: float = 0.5,
    up: Literal["camera", "nerfstudio"] = "camera",
) -> Float[Tensor, "steps 3 4"]:
    """nerfstudio 1.1.5's ``get_spiral_path`` (same arguments, same path), computed in float64 throughout.

    The camera moves on ``radius * (cos t, -sin t, -sin(zrate t))`` in its own frame, ``rots`` turns, always looking
    at the point ``focal`` units in front of where it started. ``up`` is the vector each pose keeps upright, in that
    frame: ``"camera"`` (the default) the starting camera's own up, ``+y``, so every frame has the starting
    camera's roll; ``"nerfstudio"`` nerfstudio's choice, the starting camera's *world* z axis read as a local vector
    (its ``c2w[:3, 2]``), which keeps Blender-like cameras upright but turns forward-facing captures such as horns
    upside down (docs/after_training.md).
    """
    if up not in ("camera", "nerfstudio"):
        raise ValueError(f"up must be 'camera' or 'nerfstudio', got {up!r}.")
    c2w = torch.cat([camera_to_world.double(), torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
    up_vector = c2w[:3, 2] if up == "nerfstudio" else torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    target = torch.tensor([0.0, 0.0, -float(focal)], dtype=torch.float64)
    poses = []
    for theta in torch.linspace(0.0, 2.0 * math.pi * rots, steps + 1, dtype=torch.float64)[:-1]:
        centre = torch.stack([torch.cos(theta), -torch.sin(theta), -torch.sin(theta * zrate)]) * radius
        z = _normalize(centre - target)  # nerfstudio's viewmatrix(lookat=centre - target, up, pos=centre)
        x = _normalize(torch.linalg.cross(_normalize(up_vector), z))
        y = _normalize(torch.linalg.cross(z, x))
        local = torch.eye(4, dtype=torch.float64)
        local[:3] = torch.stack([x, y, z, centre], dim=1)
        poses.append((c2w @ local)[:3])
    return torch.stack(poses).to(camera_to_world.dtype)


def camera_path_dict(
    poses: Float[Tensor, "n 3 4"], fy: float, width: int, height: int, seconds: float
) -> Dict[str, Any]:
    """The viewer's camera-path JSON for ``ns-render camera-path`` (perspective, one focal length for x and y)."""
    fov = math.degrees(2 * math.atan(height / 2 / fy))
    frames = []
    for pose in poses.double():
        matrix = torch.cat([pose, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)])
        frames.append({"camera_to_world": matrix.flatten().tolist(), "fov": fov, "aspect": width / height})
    return {
        "camera_type": "perspective",
        "render_height": int(height),
        "render_width": int(width),
        "seconds": float(seconds),
        "fps": len(frames) / seconds,
        "camera_path": frames,
    }


@dataclass
class WriteCameraPath:
    """Write a camera-path JSON (an orbit, or nerfstudio's spiral) from a run's cameras, for ns-render camera-path."""

    load_config: Path
    """The run's config.yml."""
    output_path: Path = Path("camera_path.json")
    """Where to write the JSON."""
    kind: Literal["orbit", "spiral"] = "orbit"
    """orbit: a circle around what the training cameras look at; spiral: ns-render spiral's path."""
    seconds: float = 4.0
    """Length of the video."""
    frame_rate: int = 24
    """Frames per second (the path has seconds * frame_rate poses)."""
    radius: float = 0.1
    """Spiral only: its radius (ns-render spiral's default)."""
    spiral_up: Literal["camera", "nerfstudio"] = "camera"
    """Spiral only: keep the first eval camera's own up (camera), or ns-render spiral's up vector (nerfstudio), which
    turns forward-facing captures upside down."""

    def main(self) -> None:
        if not self.seconds > 0 or self.frame_rate < 1:
            raise ValueError(f"--seconds must be > 0 and --frame-rate >= 1; got {self.seconds} and {self.frame_rate}")
        from nerfstudio.utils.eval_utils import eval_setup

        _, pipeline, _, _ = eval_setup(self.load_config, test_mode="test")
        steps = max(1, round(self.seconds * self.frame_rate))
        if self.kind == "orbit":
            cameras = pipeline.datamanager.train_dataset.cameras
            poses = orbit_poses(cameras.camera_to_worlds, steps)
        else:  # ns-render spiral's start: the first eval camera, and its focal length as the look-at distance
            cameras = pipeline.datamanager.eval_dataset.cameras
            focal = float(torch.minimum(cameras.fx[0], cameras.fy[0]))
            poses = spiral_poses(cameras.camera_to_worlds[0], focal, steps, self.radius, up=self.spiral_up)
        width, height, fy = int(cameras.width[0]), int(cameras.height[0]), float(cameras.fy[0])
        self.output_path.parent.mkdir(parents=True, exist_ok=True)
        self.output_path.write_text(json.dumps(camera_path_dict(poses, fy, width, height, self.seconds), indent=1))
        print(f"Wrote {steps} poses ({self.kind}, {width}x{height}) to {self.output_path}")


def entrypoint() -> None:
    tyro.cli(WriteCameraPath).main()


if __name__ == "__main__":
    entrypoint()
