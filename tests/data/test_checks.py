"""Bad captures fail at setup with an error naming the file or frame and the fix (one test per row of
docs/bad_input.md), and good ones pass the checks unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image
from tests.data.test_dataparsers import make_blender, make_nerfstudio, train
from tests.test_end_to_end import flat

from poro_nerfstudio.data.dataparsers import PoroAutoDataParserConfig
from poro_nerfstudio.data.checks import DataError, check_transforms


def edit(root: Path, change) -> Path:
    """A nerfstudio capture whose transforms.json went through ``change(meta)``."""
    data = make_nerfstudio(root)
    path = data / "transforms.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))
    return data


def parse(data: Path):
    """What ns-train does first with --data: resolve the layout (which runs the checks)."""
    return PoroAutoDataParserConfig(data=data).resolved()


def test_good_captures_pass(tmp_path: Path):
    assert check_transforms(make_nerfstudio(tmp_path / "ns") / "transforms.json") > 0
    blender = make_blender(tmp_path / "b")
    assert check_transforms(blender / "transforms_train.json", image_suffix=".png") > 0
    assert type(parse(tmp_path / "ns")).__name__ == "NerfstudioDataParserConfig"


def test_invalid_json_names_the_line(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    (data / "transforms.json").write_text('{"frames": [\n  {"file_path": "a.png",}\n]}')
    with pytest.raises(DataError, match=r"transforms.json is not valid JSON: .* at line 2"):
        parse(data)


def test_not_an_object(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    (data / "transforms.json").write_text("[1, 2]")
    with pytest.raises(DataError, match=r"expected a JSON object with a 'frames' list, got a list"):
        parse(data)


def test_no_frames(tmp_path: Path):
    with pytest.raises(DataError, match=r"has no 'frames' list: there are no images to train on"):
        parse(edit(tmp_path, lambda meta: meta.pop("frames")))


def test_empty_frames(tmp_path: Path):
    with pytest.raises(DataError, match=r"has an empty 'frames' list"):
        parse(edit(tmp_path, lambda meta: meta.update(frames=[])))


def test_frame_without_matrix(tmp_path: Path):
    with pytest.raises(DataError, match=r"frame 2 needs both 'file_path' and 'transform_matrix'"):
        parse(edit(tmp_path, lambda meta: meta["frames"][2].pop("transform_matrix")))


@pytest.mark.parametrize("matrix", [[[1, 0, 0], [0, 1, 0], [0, 0, 1]], [[1, 0, 0, 0]] * 3 + [[0, 0, 0, "x"]],
                                    [[float("nan"), 0, 0, 0]] * 4], ids=["3x3", "text", "nan"])
def test_bad_matrix(tmp_path: Path, matrix):
    with pytest.raises(DataError, match=r"frame 1 has a transform_matrix that is not a 4x4"):
        parse(edit(tmp_path, lambda meta: meta["frames"][1].update(transform_matrix=matrix)))


def test_missing_image_names_the_frame(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    (data / "images" / "frame_00003.png").unlink()
    with pytest.raises(DataError, match=r"frame 3's image images/frame_00003.png does not exist"):
        parse(data)


def test_downscaled_copy_is_enough(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    (data / "images_2").mkdir()
    (data / "images" / "frame_00003.png").rename(data / "images_2" / "frame_00003.png")
    assert check_transforms(data / "transforms.json") > 0


def test_unreadable_image(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    (data / "images" / "frame_00001.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match=r"frame 1's image .*frame_00001.png cannot be read as an image"):
        parse(data)


def test_mixed_image_sizes(tmp_path: Path):
    data = make_nerfstudio(tmp_path)
    Image.new("RGB", (7, 5)).save(data / "images" / "frame_00002.png")
    with pytest.raises(DataError, match=r"its images have different sizes: .*7x5 \(frame_00002.png\)"):
        parse(data)


def test_blender_split_with_missing_image(tmp_path: Path):
    data = make_blender(tmp_path)
    (data / "test" / "r_1.png").unlink()
    from poro_nerfstudio.data.dataparsers import PoroBlenderDataParserConfig

    parser = PoroBlenderDataParserConfig(data=data).setup()
    parser.get_dataparser_outputs("train")  # the train split is whole
    with pytest.raises(DataError, match=r"transforms_test.json: frame 1's image ./test/r_1.png does not exist"):
        parser.get_dataparser_outputs("test")


@pytest.mark.slow
def test_ns_train_on_an_empty_frames_list_fails_before_training(tmp_path: Path):
    data = edit(tmp_path / "data", lambda meta: meta.update(frames=[]))
    (tmp_path / "out").mkdir()
    proc = train(data, tmp_path / "out")
    assert proc.returncode != 0
    assert "has an empty 'frames' list" in flat(proc.stdout + proc.stderr)
    assert not list((tmp_path / "out").rglob("*.ckpt"))


def test_blender_folder_without_a_split_json(tmp_path: Path):
    data = make_blender(tmp_path)
    (data / "transforms_val.json").unlink()
    from poro_nerfstudio.data.dataparsers import PoroBlenderDataParserConfig

    with pytest.raises(ValueError, match=r"has no transforms_val.json; a Blender-synthetic scene folder needs"):
        PoroBlenderDataParserConfig(data=data).setup().get_dataparser_outputs("val")


def test_stated_size_that_is_not_the_image(tmp_path: Path):
    """A frame's own 'w'/'h' (no top-level ones) that disagree with its image; then top-level ones that disagree
    with every image (nerfstudio applies those to every frame). The downscaled-copy case is not compared."""

    def per_frame(meta):
        for frame in meta["frames"]:
            frame["w"], frame["h"] = meta["w"], meta["h"]
        del meta["w"], meta["h"]
        meta["frames"][3]["w"] = 30

    with pytest.raises(DataError, match=r"frame 3 is stated as 30x18 \('w'/'h' in the frame\) but its image "
                                        r"frame_00003.png is 24x18"):  # fmt: skip
        parse(edit(tmp_path / "a", per_frame))
    with pytest.raises(DataError, match=r"frame 0 is stated as 24x20 \('w'/'h' at the top of the file"):
        parse(edit(tmp_path / "b", lambda meta: meta.update(h=20)))
    with pytest.raises(DataError, match=r"'w'/'h' \(in the frame\) are \['wide', 18\], not whole numbers"):
        parse(edit(tmp_path / "c", lambda meta: (per_frame(meta), meta["frames"][0].update(w="wide"))))
    assert check_transforms(edit(tmp_path / "d", lambda meta: None) / "transforms.json") > 0


def test_white_border_fraction_worked_example():
    import torch

    from poro_nerfstudio.data.checks import white_border_fraction

    image = torch.ones(4, 4, 3)
    image[0, 0] = 0.0  # 12 border pixels (4 + 4 + 2 + 2), one of them black
    assert white_border_fraction(image) == 11 / 12
    image[1:3, 1:3] = 0.0  # the interior is not read
    assert white_border_fraction(image) == 11 / 12
    assert white_border_fraction(torch.full((4, 4, 3), 249 / 255)) == 0.0  # below 8-bit 250 is not white


class FakeDataset:
    """What the check reads of nerfstudio's InputDataset: its length, the float images and the dataparser outputs."""

    def __init__(self, images, alpha_color=None):
        from types import SimpleNamespace

        self.images, self._dataparser_outputs = images, SimpleNamespace(alpha_color=alpha_color)

    def __len__(self):
        return len(self.images)

    def get_image_float32(self, index):
        return self.images[index]


def test_black_background_on_white_images_is_refused_and_other_cases_pass():
    import torch

    from poro_nerfstudio.data.checks import check_background_matches_images

    on_white = torch.ones(10, 12, 3)
    on_white[3:7, 4:8] = 0.2  # an object in the middle
    with pytest.raises(DataError, match=r"background-color black, but the training images are composited on white: "
                                        r"100% of the border pixels of 3 of them"):  # fmt: skip
        check_background_matches_images("black", FakeDataset([on_white] * 3))
    check_background_matches_images("white", FakeDataset([on_white] * 3))  # white on white: right
    check_background_matches_images("black", FakeDataset([on_white.clone() * 0.5] * 3))  # a grey border: a real scene
    check_background_matches_images("black", FakeDataset([torch.ones(10, 12, 4)] * 3))  # RGBA: the model blends it


@pytest.mark.slow
def test_ns_train_with_black_background_on_the_bundled_scene_fails_before_training(tmp_path: Path):
    """The bundled Blender scene's RGBA images are composited on white by the loader (alpha-color white): a black
    background is refused at setup, naming both fixes, and no step runs (no checkpoint)."""
    import subprocess

    from tests.test_end_to_end import train_cmd

    cmd = train_cmd(tmp_path, 3, "--steps-per-save", "1", "--pipeline.model.background-color", "black")
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert proc.returncode != 0
    text = flat(proc.stdout + proc.stderr)
    assert ("--pipeline.model.background-color black, but the training images are composited on white (the data "
            "loader composites their alpha on white") in text, text[-3000:]  # fmt: skip
    assert "`poro-data --alpha-color black`" in text
    assert not list(tmp_path.rglob("*.ckpt"))
