"""The benchmark protocol's scenes and test views.

- Blender-synthetic scenes (``transforms_{train,val,test}.json``, RGBA PNGs): every 8th of the 200 test views
  (r_0, r_8, ..., r_192: 25 views), white background, the same views for every method; a method evaluated on fewer
  views uses an evenly spaced subset of them (:func:`select_views`).
- Real captures (nerfstudio-data: one ``transforms.json`` that lists its test images): the json's test images, read
  by ``nerfstudio-data`` as they are (its own scale and orientation), no background colour.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import List, Optional, Sequence

from benchmarks.files import write_text

PROTOCOL_EVERY = 8  # the benchmark protocol: every 8th of the 200 Blender test views (r_0, r_8, ..., r_192)
PROTOCOL_VIEWS = 25  # 200 / 8


def _view_number(file_path: str) -> Optional[int]:
    m = re.search(r"r_(\d+)$", file_path)
    return int(m.group(1)) if m else None


def is_real_capture(scene: Path) -> bool:
    """A nerfstudio-data capture (``transforms.json`` with a test list), read by ``nerfstudio-data`` as it is."""
    return (Path(scene) / "transforms.json").is_file() and not (Path(scene) / "transforms_train.json").is_file()


def protocol_scene(scene: Path, cache_dir: Path) -> Path:
    """A folder that reads as ``scene`` with only the protocol's test views: every 8th of the 200 (r_0, r_8, ...).

    The folder holds symlinks to ``scene``'s image folders and its train/val transforms, and a filtered
    ``transforms_test.json``. Views are picked by their Blender name ``r_<n>`` with ``n % 8 == 0``, so a scene whose
    test split already holds only those (lego_400, the bundled mic) keeps all of them. Every method reads this
    folder, so every method sees the same views. A real capture is returned as it is (its json lists the test
    images, the same for every method).
    """
    scene = Path(scene).resolve()
    if is_real_capture(scene):
        return scene
    transforms = scene / "transforms_test.json"
    if not transforms.is_file():
        raise ValueError(f"scene {scene} has no transforms_test.json; pass a Blender-synthetic scene folder.")
    meta = json.loads(transforms.read_text())
    numbers = [_view_number(fr["file_path"]) for fr in meta["frames"]]
    if any(n is None for n in numbers):
        raise ValueError(
            f"{transforms}: test frames must be named r_<n> (Blender layout) to pick the protocol's every "
            f"{PROTOCOL_EVERY}th view; got e.g. {meta['frames'][0]['file_path']!r}."
        )
    meta["frames"] = [fr for fr, n in zip(meta["frames"], numbers) if n % PROTOCOL_EVERY == 0]
    out = cache_dir / f"{scene.name}_every{PROTOCOL_EVERY}"
    out.mkdir(parents=True, exist_ok=True)
    for entry in scene.iterdir():
        if entry.name != "transforms_test.json":
            _link(out / entry.name, entry.resolve())
    text = json.dumps(meta, indent=1)
    if not (out / "transforms_test.json").is_file() or (out / "transforms_test.json").read_text() != text:
        write_text(out / "transforms_test.json", text)
    return out


def _link(link: Path, target: Path) -> None:
    """``link`` -> ``target``, replacing whatever ``link`` was unless it already points there."""
    if link.is_symlink() and link.resolve() == target:
        return
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(target, target_is_directory=target.is_dir())


def protocol_view_names(scene: Path) -> List[str]:
    """Names (``r_<n>``) of the protocol's test views of ``scene``, in order."""
    meta = json.loads((Path(scene) / "transforms_test.json").read_text())
    names = [Path(fr["file_path"]).name for fr in meta["frames"]]
    return [n for n in names if (_view_number(n) or 0) % PROTOCOL_EVERY == 0]


def eval_view_files(scene: Path, names: Sequence[str]) -> List[Path]:
    """The image files of the test views ``names`` (file stems, as :func:`benchmarks.evaluation.evaluate` records
    them in ``eval_views``) of ``scene``, in the order given: a Blender scene's ``transforms_test.json`` frames
    (``./test/r_0`` names ``test/r_0.png``), a real capture's ``transforms.json`` frames (a path with its suffix).
    Raises ``ValueError`` naming a view the json does not list."""
    scene = Path(scene)
    meta = json.loads((scene / ("transforms.json" if is_real_capture(scene) else "transforms_test.json")).read_text())
    by_stem = {}
    for frame in meta["frames"]:
        path = scene / frame["file_path"]
        by_stem[path.stem] = path if path.suffix else path.with_suffix(".png")
    missing = [n for n in names if n not in by_stem]
    if missing:
        raise ValueError(f"{scene}: no test view named {missing[0]!r} in its transforms json; were the runs trained on "
                         "another copy of the scene? Pass the --data-root they used.")
    return [by_stem[n] for n in names]


def select_views(n: int, total: int) -> List[int]:
    """``n`` evenly spaced indices among ``total`` views: 5 of 25 gives [0, 5, 10, 15, 20]; n >= total gives all."""
    if n < 1:
        raise ValueError(f"eval_views must be >= 1, got {n}.")
    if n >= total:
        return list(range(total))
    return [i * total // n for i in range(n)]


def resolve_scene(name: str, data_root: Path) -> Path:
    """A scene folder given as a path or as a name under ``data_root``; exits with the fix if it is neither a
    Blender scene (``transforms_train.json``) nor a real capture (:func:`is_real_capture`)."""
    scene = Path(name) if Path(name).is_dir() else Path(data_root) / name
    if not (scene / "transforms_train.json").is_file() and not is_real_capture(scene):
        raise SystemExit(f"scene {scene} is neither a Blender scene folder (transforms_train.json) nor a real "
                         "capture (transforms.json); pass scene folders, or names under --data-root.")
    return scene
