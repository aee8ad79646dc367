"""A forward-facing capture rendered from a procedural scene: a near subject in front of a textured surface some way
behind it, the cameras facing both (the geometry of LLFF's flower: a flower before dense leaves), written as a
nerfstudio-data folder (``transforms.json`` with its split, PNG images). The scene rules are checked on its geometry,
not on a scene's name (``tests/data/test_scene.py``; ``docs/real_captures.md``).

    python -m benchmarks.forward_capture --out SCENES/forward_flower          # 504x378, 34 views, LLFF's hold-out
    python -m benchmarks.forward_capture --out /tmp/tiny --width 64 --views 10  # a tiny one, as the tests make

The scene, in world units with OpenGL cameras (looking along -z):

- the *subject*: a flower of 7 spheres (a centre and a ring of petals, radius ``0.34``) about ``(0, 0, -D)``,
  ``D = 3``, with painted stripes and dots, lit by a distant light (Lambert, ambient 0.35);
- the *backdrop*: a plane ``D_b = 3 D`` away, tilted 20 degrees about the vertical axis, textured with leaf-like
  patches (a sum of randomly oriented sinusoids, thresholded softly into light and dark greens), detail of about
  ``0.15 - 0.5`` units: ~7-25 px at its distance;
- the *cameras*: ``views`` positions jittered on a grid in the plane ``z = 0`` spanning ``+-0.45`` by ``+-0.34``
  (a baseline of ~0.3 of the subject's distance, as a handheld LLFF capture), each aimed at the subject
  (``--aim subject``, a photographer framing the flower: the optical axes meet there) or at ``(0, 0, -4 D)``
  (``--aim ahead``: nearly parallel axes), with a rotation jitter of 1.5 degrees; pinhole, LLFF's field of view
  (``fl = 0.8355 W``: 421 px at 504).

Every pixel averages a 2x2 grid of rays (a camera's pixel integrates its footprint; without it the backdrop aliases).
The json carries the depth bounds an LLFF conversion does (``llff_bounds_min_near`` / ``llff_bounds_max_far``: the
least 0.1 and the most 99.9 percentile of the views' depths; LLFF computes them from COLMAP's points per view), and
nothing more: no points.
Every 8th view is held out for test (LLFF's protocol), so 34 views give 29 training views, as the flower has.
Where it breaks: the scene is fixed by ``--seed`` (textures and jitter), not a model of any one real capture.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
from PIL import Image

DEPTH = 3.0
"""The subject's distance from the cameras' plane."""
BACKDROP = 3.0 * DEPTH
"""The backdrop's distance on the central axis."""


def _look_at(origin: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OpenGL camera-to-world [3, 4] at ``origin`` looking at ``target`` (y up)."""
    back = torch.nn.functional.normalize(origin - target, dim=0)
    right = torch.nn.functional.normalize(torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=back.dtype), back), dim=0)
    up = torch.linalg.cross(back, right)
    return torch.cat([torch.stack([right, up, back], dim=1), origin[:, None]], dim=1)


def _rotation(axis: torch.Tensor, angle: float) -> torch.Tensor:
    axis = torch.nn.functional.normalize(axis, dim=0)
    k = torch.tensor([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]], dtype=axis.dtype)
    return torch.eye(3, dtype=axis.dtype) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def camera_poses(views: int, seed: int, aim: str = "subject") -> torch.Tensor:
    """[views, 3, 4] camera-to-world matrices (module docstring), row by row on a jittered grid."""
    g = torch.Generator().manual_seed(seed)
    cols = math.ceil(math.sqrt(views * 4 / 3))
    rows = math.ceil(views / cols)
    poses = []
    for i in range(views):
        r, c = divmod(i, cols)
        x = (c / max(cols - 1, 1) - 0.5) * 0.9 + (torch.rand((), generator=g).item() - 0.5) * 0.08
        y = (0.5 - r / max(rows - 1, 1)) * 0.68 + (torch.rand((), generator=g).item() - 0.5) * 0.06
        target = torch.tensor([0.0, 0.0, -DEPTH if aim == "subject" else -4 * DEPTH], dtype=torch.float64)
        pose = _look_at(torch.tensor([x, y, 0.0], dtype=torch.float64), target)
        jitter = _rotation(torch.randn(3, generator=g, dtype=torch.float64), math.radians(1.5))
        pose[:, :3] = jitter @ pose[:, :3]
        poses.append(pose)
    return torch.stack(poses)


class Scene:
    """The procedural scene of the module docstring: :meth:`shade` gives the colour seen along each ray."""

    def __init__(self, seed: int) -> None:
        g = torch.Generator().manual_seed(seed + 1)
        r = 0.34 * DEPTH / 3.0
        centre = torch.tensor([0.0, 0.0, -DEPTH], dtype=torch.float64)
        angles = torch.arange(6, dtype=torch.float64) * (2 * math.pi / 6) + 0.3
        ring = torch.stack([torch.cos(angles) * 1.9 * r, torch.sin(angles) * 1.9 * r, 0.25 * r * torch.ones(6, dtype=torch.float64)], 1)
        self.centres = torch.cat([centre[None], centre + ring])
        self.radii = torch.tensor([1.1 * r] + [r] * 6, dtype=torch.float64)
        self.albedo = torch.tensor([[0.95, 0.78, 0.15]] + [[0.88, 0.32, 0.55]] * 6, dtype=torch.float64)
        tilt = math.radians(20.0)
        self.plane_normal = torch.tensor([math.sin(tilt), 0.0, math.cos(tilt)], dtype=torch.float64)
        self.plane_point = torch.tensor([0.0, 0.0, -BACKDROP], dtype=torch.float64)
        self.waves = torch.randn(12, 2, generator=g, dtype=torch.float64)
        self.waves = self.waves / self.waves.norm(dim=1, keepdim=True) * torch.linspace(2 * math.pi / 0.5, 2 * math.pi / 0.15, 12, dtype=torch.float64)[:, None]
        self.phases = torch.rand(12, generator=g, dtype=torch.float64) * 2 * math.pi
        self.light = torch.nn.functional.normalize(torch.tensor([0.4, 0.7, 0.6], dtype=torch.float64), dim=0)

    def _leaves(self, points: torch.Tensor) -> torch.Tensor:
        """Leaf-like patches on the backdrop at ``points`` [n, 3]: two greens and a yellowish highlight."""
        u = torch.linalg.cross(torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), self.plane_normal)
        uv = torch.stack([(points * u).sum(-1), points[:, 1]], -1)
        waves = torch.sin(uv @ self.waves.T + self.phases)
        a = torch.sigmoid(4.0 * waves[:, :6].sum(-1))
        b = torch.sigmoid(5.0 * (waves[:, 6:].sum(-1) - 0.8))
        dark = torch.tensor([0.10, 0.28, 0.08], dtype=torch.float64)
        light = torch.tensor([0.35, 0.62, 0.20], dtype=torch.float64)
        highlight = torch.tensor([0.80, 0.85, 0.40], dtype=torch.float64)
        colour = dark + a[:, None] * (light - dark)
        return colour + b[:, None] * (highlight - colour) * 0.7

    def shade(self, origins: torch.Tensor, directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """RGB [n, 3] in [0, 1] and the distance to the first surface [n] along unit ``directions`` [n, 3] from
        ``origins`` [n, 3] (float64)."""
        n = origins.shape[0]
        best = torch.full((n,), math.inf, dtype=torch.float64)
        hit_sphere = torch.full((n,), -1, dtype=torch.long)
        for k, (c, r) in enumerate(zip(self.centres, self.radii)):
            oc = origins - c
            b = (oc * directions).sum(-1)
            disc = b * b - (oc * oc).sum(-1) + r * r
            t = -b - torch.sqrt(disc.clamp(min=0))
            closer = (disc > 0) & (t > 0) & (t < best)
            best = torch.where(closer, t, best)
            hit_sphere = torch.where(closer, k, hit_sphere)
        denom = (directions * self.plane_normal).sum(-1)
        t_plane = ((self.plane_point - origins) * self.plane_normal).sum(-1) / denom
        colour = self._leaves(origins + t_plane[:, None] * directions)
        on_sphere = hit_sphere >= 0
        if on_sphere.any():
            idx = hit_sphere[on_sphere]
            p = origins[on_sphere] + best[on_sphere, None] * directions[on_sphere]
            normal = (p - self.centres[idx]) / self.radii[idx, None]
            lambert = 0.35 + 0.65 * (normal @ self.light).clamp(min=0)
            local = p - self.centres[idx]
            stripes = 0.75 + 0.25 * torch.sin(28.0 * local[:, 0] + 17.0 * local[:, 1])
            dots = 1.0 - 0.5 * (torch.sin(60.0 * local[:, 0]) * torch.sin(60.0 * local[:, 1]) > 0.6).double()
            pattern = torch.where(idx == 0, dots, stripes)
            colour[on_sphere] = (self.albedo[idx] * pattern[:, None] * lambert[:, None]).clamp(0, 1)
        return colour.clamp(0, 1), torch.where(on_sphere, best, t_plane)


def render_view(scene: Scene, pose: torch.Tensor, width: int, height: int, focal: float,
                supersample: int = 2) -> tuple[np.ndarray, torch.Tensor]:
    """The [height, width, 3] uint8 image of ``pose`` (OpenGL camera-to-world [3, 4]), ``supersample``^2 rays per
    pixel, and the depths (along the optical axis) of every ray's first surface."""
    s = supersample
    offsets = (torch.arange(s, dtype=torch.float64) + 0.5) / s
    jj, ii = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij")
    total = torch.zeros(height * width, 3, dtype=torch.float64)
    depths = []
    for dy in offsets:
        for dx in offsets:
            x = (ii + dx - width / 2) / focal
            y = -(jj + dy - height / 2) / focal
            d_cam = torch.stack([x, y, -torch.ones_like(x)], -1).reshape(-1, 3)
            d = torch.nn.functional.normalize(d_cam @ pose[:, :3].T, dim=-1)
            colour, t = scene.shade(pose[:, 3].expand_as(d), d)
            total += colour
            depths.append(t * (d @ -pose[:, 2]))
    image = (total / (s * s)).reshape(height, width, 3)
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy(), torch.cat(depths)


def write_capture(out: Path, width: int = 504, views: int = 34, seed: int = 0, supersample: int = 2,
                  aim: str = "subject") -> Path:
    """Render the capture into ``out`` (``transforms.json`` + ``images/``); returns ``out``."""
    height = round(width * 3 / 4)
    focal = 0.8355 * width
    out.mkdir(parents=True, exist_ok=True)
    (out / "images").mkdir(exist_ok=True)
    scene = Scene(seed)
    poses = camera_poses(views, seed, aim)
    frames, names, near, far = [], [], [], []
    for i, pose in enumerate(poses):
        name = f"images/view_{i:03d}.png"
        image, depth = render_view(scene, pose, width, height, focal, supersample)
        Image.fromarray(image).save(out / name)
        near.append(float(torch.quantile(depth.float(), 0.001)))
        far.append(float(torch.quantile(depth.float(), 0.999)))
        frames.append({"file_path": name, "transform_matrix": torch.cat([pose, torch.tensor([[0, 0, 0, 1.0]], dtype=pose.dtype)]).tolist()})
        names.append(name)
    test = [n for i, n in enumerate(names) if i % 8 == 0]
    meta = {
        "_comment": f"benchmarks.forward_capture --width {width} --views {views} --seed {seed} --aim {aim}: a near subject at "
                    f"distance {DEPTH} before a textured backdrop at {BACKDROP}, cameras facing both",
        "camera_model": "OPENCV", "w": width, "h": height, "fl_x": focal, "fl_y": focal, "cx": width / 2,
        "cy": height / 2, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames,
        "train_filenames": [n for n in names if n not in test], "val_filenames": test, "test_filenames": test,
        # What an LLFF conversion carries: the 0.1 / 99.9 percentiles of each view's depths, the least and the most.
        "llff_bounds_min_near": min(near), "llff_bounds_max_far": max(far),
    }
    (out / "transforms.json").write_text(json.dumps(meta, indent=1))
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="the capture's folder (created)")
    parser.add_argument("--width", type=int, default=504, help="image width; height is 3/4 of it")
    parser.add_argument("--views", type=int, default=34, help="cameras; every 8th is a test view")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--supersample", type=int, default=2, help="rays per pixel along each axis")
    parser.add_argument("--aim", choices=("subject", "ahead"), default="subject", help="where the cameras point")
    args = parser.parse_args(argv)
    write_capture(args.out, args.width, args.views, args.seed, args.supersample, args.aim)
    print(f"wrote {args.views} views of {args.width}x{round(args.width * 3 / 4)} to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
