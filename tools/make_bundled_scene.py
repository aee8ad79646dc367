"""Make the bundled default scene: a 100x100 copy of the CC-0 Blender ``mic`` scene, with a subset of the views.

The source is a 200x200 copy of the Blender-synthetic ``mic`` scene (Mildenhall et al., ECCV 2020; the model is
"mic" by up3d.de, CC-0). Images are downscaled with Lanczos in premultiplied alpha, as the 200 px copies were made
from the 800 px originals, so edges do not pick up a dark or light fringe. Poses and ``camera_angle_x`` are unchanged
(the field of view does not depend on the resolution).

Usage::

    python tools/make_bundled_scene.py SOURCE_DIR poro_nerfstudio/data/scene_data/mic_100
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from PIL import Image

SIZE = 100  # px: small enough that the bundled scene trains to >20 dB in a few CPU minutes
TRAIN_EVERY = 2  # 100 -> 50 training views: enough coverage of the turntable, half the bytes
VAL_EVERY = 25  # 100 -> 4 validation views: nerfstudio only draws one now and then during training
TEST_EVERY = 8  # 200 -> 25 test views: the project's benchmark protocol (every 8th test view)


def downscale(src: Path, dst: Path) -> None:
    """Lanczos-downscale an RGBA PNG in premultiplied alpha."""
    rgba = np.asarray(Image.open(src).convert("RGBA"), dtype=np.float64) / 255.0
    alpha = rgba[..., 3:4]
    premult = np.concatenate([rgba[..., :3] * alpha, alpha], axis=-1)
    channels = [
        np.asarray(Image.fromarray(premult[..., c].astype(np.float32), mode="F").resize((SIZE, SIZE), Image.LANCZOS))
        for c in range(4)
    ]
    out = np.clip(np.stack(channels, axis=-1), 0.0, 1.0)
    a = out[..., 3:4]
    rgb = np.where(a > 0, out[..., :3] / np.maximum(a, 1e-8), 0.0)
    img = np.concatenate([np.clip(rgb, 0, 1), a], axis=-1)
    Image.fromarray(np.round(img * 255).astype(np.uint8), mode="RGBA").save(dst, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path)
    parser.add_argument("dest", type=Path)
    args = parser.parse_args()
    for split, every in (("train", TRAIN_EVERY), ("val", VAL_EVERY), ("test", TEST_EVERY)):
        meta = json.loads((args.source / f"transforms_{split}.json").read_text())
        frames = meta["frames"][::every]
        (args.dest / split).mkdir(parents=True, exist_ok=True)
        for frame in frames:
            rel = frame["file_path"].removeprefix("./")
            downscale(args.source / f"{rel}.png", args.dest / f"{rel}.png")
        meta["frames"] = frames
        (args.dest / f"transforms_{split}.json").write_text(json.dumps(meta, indent=1))


if __name__ == "__main__":
    main()
