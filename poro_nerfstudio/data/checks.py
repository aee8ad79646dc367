"""Checks of a capture's files before nerfstudio parses them: each problem named, with its file or frame and a fix.

nerfstudio's parsers fail on bad input deep inside (``IndexError: too many indices`` for an empty ``frames`` list,
a ``torch.stack`` error in collation for images of mixed sizes, a traceback for invalid JSON). These checks run when
the dataparser is set up, before any image is loaded for training, and raise :class:`DataError` (a ``ValueError``).

Contract: :func:`check_transforms` reads the JSON and the image *headers* only (PIL reads the size without decoding
the pixels), so it costs milliseconds per image. It checks what every frame needs (``file_path`` and a 4x4 or 3x4
``transform_matrix`` of finite numbers), that each image exists (or a downscaled copy in ``images_2``, ``_4`` or
``_8``, which nerfstudio-data also reads), that all images of a file have one size, and that the size the json
states (``w``/``h`` at the top, which nerfstudio then applies to every frame, else each frame's own) is the image's.
Where it breaks: a frame read from a downscaled copy is not compared with ``w``/``h`` (nerfstudio rescales those).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Optional

DOWNSCALED = (2, 4, 8)
"""nerfstudio-data's downscaled image folders: ``images_2`` etc. beside ``images``."""


class DataError(ValueError):
    """The capture's files cannot be trained on as they are; the message says which file and what to do."""


def load_json(path: Path) -> dict:
    """The parsed JSON object in ``path``, or :class:`DataError` naming the file and the line of a syntax error."""
    try:
        text = path.read_text()
    except OSError as err:
        raise DataError(f"{path}: cannot read it ({err.strerror}). Check the path passed to --data.") from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DataError(
            f"{path} is not valid JSON: {err.msg} at line {err.lineno}, column {err.colno}. Fix the file (or re-run "
            "ns-process-data, which writes it)."
        ) from err
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a JSON object with a 'frames' list, got a {type(data).__name__}.")
    return data


def _image_path(base: Path, file_path: str) -> Optional[Path]:
    """The image a frame names, or a downscaled copy of it; None when neither exists."""
    path = base / file_path
    if path.is_file():
        return path
    for factor in DOWNSCALED:
        copy = path.parent.with_name(f"{path.parent.name}_{factor}") / path.name
        if copy.is_file():
            return copy
    return None


def _check_matrix(path: Path, index: int, matrix) -> None:
    rows = matrix if isinstance(matrix, list) else None
    ok = rows is not None and len(rows) in (3, 4) and all(isinstance(r, list) and len(r) == 4 for r in rows)
    if ok:
        ok = all(isinstance(v, (int, float)) and math.isfinite(v) for r in rows for v in r)
    if not ok:
        raise DataError(
            f"{path}: frame {index} has a transform_matrix that is not a 4x4 (or 3x4) list of finite numbers: "
            f"{str(matrix)[:80]}. Each frame needs its camera-to-world matrix (OpenGL convention)."
        )


def check_transforms(path: Path, image_suffix: str = "") -> int:
    """Check a transforms file (nerfstudio's ``transforms.json`` or Blender's ``transforms_<split>.json``) and the
    images it names; return the number of frames. ``image_suffix`` is appended to each ``file_path`` (Blender's
    json names images without ``.png``).

    Example: ``{"frames": []}`` -> DataError "... has no frames ..."; a frame whose image is missing -> DataError
    naming the frame, its ``file_path`` and where it looked.
    """
    from PIL import Image

    data = load_json(path)
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        what = "no 'frames' list" if not isinstance(frames, list) else "an empty 'frames' list"
        raise DataError(
            f"{path} has {what}: there are no images to train on. A nerfstudio capture lists one entry per image, "
            "with file_path and transform_matrix (ns-process-data writes it)."
        )
    sizes: dict = {}
    stated_mismatch: Optional[str] = None
    for index, frame in enumerate(frames):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise DataError(f"{path}: frame {index} needs both 'file_path' and 'transform_matrix'; got {str(frame)[:80]}.")
        _check_matrix(path, index, frame["transform_matrix"])
        image = _image_path(path.parent, str(frame["file_path"]) + image_suffix)
        if image is None:
            raise DataError(
                f"{path}: frame {index}'s image {frame['file_path']}{image_suffix} does not exist (looked in "
                f"{path.parent}, and in images_2/4/8 beside it). Restore the file or remove the frame from the json."
            )
        try:
            with Image.open(image) as im:
                size = im.size
        except OSError as err:
            raise DataError(f"{path}: frame {index}'s image {image} cannot be read as an image ({err}).") from err
        sizes.setdefault(size, image)
        if stated_mismatch is None and image == path.parent / (str(frame["file_path"]) + image_suffix):
            stated_mismatch = _stated_size_mismatch(path, index, data, frame, image, size)
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h} ({p.name})" for (w, h), p in list(sizes.items())[:3])
        raise DataError(
            f"{path}: its images have different sizes: {listed}. nerfstudio batches images of one size; resize them "
            "to one size (e.g. re-run ns-process-data) or split the capture."
        )
    if stated_mismatch is not None:
        raise DataError(stated_mismatch)
    return len(frames)


def _stated_size_mismatch(path: Path, index: int, meta: dict, frame: dict, image: Path, size) -> Optional[str]:
    """The error message when the json's ``w``/``h`` for this frame (the top-level ones win, as in nerfstudio's
    parser) are not its image's size, else None. Frames without any ``w``/``h`` (Blender) are not compared."""
    where = "at the top of the file, which nerfstudio applies to every frame" if "w" in meta or "h" in meta else "in the frame"
    stated = [meta.get(key, frame.get(key)) for key in ("w", "h")]
    if all(v is None for v in stated):
        return None
    try:
        w, h = (size[i] if v is None else int(v) for i, v in enumerate(stated))
    except (TypeError, ValueError):
        return f"{path}: frame {index}'s 'w'/'h' ({where}) are {stated}, not whole numbers of pixels."
    if (w, h) == tuple(size):
        return None
    return (
        f"{path}: frame {index} is stated as {w}x{h} ('w'/'h' {where}) but its image {image.name} is "
        f"{size[0]}x{size[1]}. nerfstudio builds the camera from the json, so its rays would miss the image or cover "
        "part of it: correct 'w'/'h' (and the intrinsics, if the image was resized) or the image."
    )


WHITE = 250 / 255
"""A pixel is white when every channel is at least this (8-bit 250: JPEG noise and anti-aliasing stay above it)."""
WHITE_BORDER_FRACTION = 0.9
"""Images whose border pixels are white at least this often are taken as composited on white (a real capture's
border is rarely 90% pure white; a Blender render composited on white is 100% white there)."""


def white_border_fraction(image) -> float:
    """The fraction of an ``[H, W, 3]`` float image's border pixels (its first and last rows and columns) that are
    white (every channel >= :data:`WHITE`). Example: a 4x4 white image with one black corner pixel -> 11/12."""
    rows = [image[0], image[-1], image[1:-1, 0], image[1:-1, -1]]
    border = [r.reshape(-1, image.shape[-1])[:, :3] for r in rows]
    white = sum(int((b >= WHITE).all(dim=-1).sum()) for b in border)
    return white / max(1, sum(b.shape[0] for b in border))


def check_background_matches_images(background: str, dataset, max_images: int = 8,
                                     dataparser: str = "poro-data") -> None:
    """:class:`DataError` when ``--pipeline.model.background-color black`` meets training images composited on white.

    The targets are the images as nerfstudio's dataset gives them (``get_image_float32``: an RGBA image is composited
    on the dataparser's ``alpha_color`` there, white for Blender scenes unless told otherwise). Three-channel targets
    whose border pixels are white at least :data:`WHITE_BORDER_FRACTION` of the time, over up to ``max_images``
    training images spread over the set, would make the model paint white fog in front of its black background.
    RGBA targets are blended with the model's own background, so any background is right for them. Decodes up to
    ``max_images`` images (milliseconds for the bundled scene).
    """
    if background != "black" or len(dataset) == 0:
        return
    picks = sorted({round(i * (len(dataset) - 1) / max(1, max_images - 1)) for i in range(max_images)})
    fractions = []
    for index in picks:
        image = dataset.get_image_float32(index)
        if image.shape[-1] == 4:
            return
        fractions.append(white_border_fraction(image))
    fraction = sum(fractions) / len(fractions)
    if fraction < WHITE_BORDER_FRACTION:
        return
    alpha = getattr(dataset._dataparser_outputs, "alpha_color", None)
    how = " (the data loader composites their alpha on white: the dataparser's alpha-color)" if alpha is not None else ""
    raise DataError(
        f"--pipeline.model.background-color black, but the training images are composited on white{how}: "
        f"{fraction:.0%} of the border pixels of {len(picks)} of them are white, so the model would learn white fog "
        "in front of a black background. Use --pipeline.model.background-color white (or auto); for RGBA images "
        f"(Blender scenes), end the command with `{dataparser} --alpha-color black` (the dataparser's subcommand and "
        "its option, after the other options) to composite them on black instead."
    )
