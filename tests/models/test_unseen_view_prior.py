"""Tier 3, the unseen-view prior in the model: patches from poses between the cameras add RegNeRF's depth smoothness
(of the expected ray coordinate, with the background at the far end) and the distortion loss, and nothing when off.

The reference is a slow loop over the patches' packed samples in float64, in the order the sampler drew them.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

from nerfstudio.cameras.cameras import Cameras

from poro_nerfstudio.rendering.regularizers import distortion_loss_packed, piecewise_spacing
from tests.models.test_poro_nerfacto import BallField, camera_rays, fill_grid, make_model
from tests.sampling.test_unseen_views import look_at_poses


def attributes(cameras: Cameras) -> SimpleNamespace:
    """What the model reads of nerfstudio's ``TrainingCallbackAttributes``: the training set's cameras."""
    return SimpleNamespace(pipeline=SimpleNamespace(datamanager=SimpleNamespace(train_dataset=SimpleNamespace(
        cameras=cameras))))


def ring_cameras(n: int = 8) -> Cameras:
    """``n`` cameras 3 units from the origin looking at it, 64 x 64 pixels, 40 px focal length (the ball ~4 px)."""
    poses = look_at_poses(n, seed=11).float()
    return Cameras(camera_to_worlds=poses, fx=40.0, fy=40.0, cx=32.0, cy=32.0, width=64, height=64)


def trained_step(**config):
    model = make_model(BallField(), **config)
    fill_grid(model)
    model.setup_unseen_views(attributes(ring_cameras()))
    model.train()
    torch.manual_seed(3)
    rays = camera_rays(8)
    outputs = model.get_outputs(rays)
    batch = {"image": torch.rand(64, 3, generator=torch.Generator().manual_seed(4))}
    return model, outputs, model.get_loss_dict(outputs, batch)


def test_off_adds_nothing():
    model, outputs, loss = trained_step(unseen_patches=0)
    assert model.unseen_sampler is None and "unseen_samples" not in outputs
    assert not any(k.startswith(("depth_smoothness", "unseen")) for k in loss)


def test_the_losses_are_a_slow_loop_over_the_drawn_patches():
    size, patches = 8, 6
    model, outputs, loss = trained_step(unseen_patches=patches, unseen_patch_size=size, depth_smoothness_mult=0.5,
                                        unseen_distortion_mult=0.25)
    s = {k: (v.detach().double() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in outputs["unseen_samples"].items()}
    assert s["num_rays"] == patches * size * size
    spacing = lambda t: piecewise_spacing(t, model.near_plane, model.config.far_plane)  # noqa: E731
    s_bar = torch.empty(s["num_rays"], dtype=torch.float64)
    for r in range(s["num_rays"]):
        mine = s["ray_indices"] == r
        w, mids = s["weights"][mine], (spacing(s["t_starts"][mine]) + spacing(s["t_ends"][mine])) / 2
        s_bar[r] = (w * mids).sum() + (1 - w.sum()) * spacing(s["t_far"][r, 0])
    d = s_bar.reshape(patches, size, size)
    pairs = [(d[p, i, j] - d[p, i + 1, j]) ** 2 + (d[p, i, j] - d[p, i, j + 1]) ** 2
             for p in range(patches) for i in range(size - 1) for j in range(size - 1)]
    expected = 0.5 * sum(float(x) for x in pairs) / len(pairs)
    assert expected > 0  # some patch crosses the ball's edge
    assert math.isclose(float(loss["depth_smoothness_loss"]), expected, rel_tol=1e-4)
    dist = distortion_loss_packed(s["weights"], spacing(s["t_starts"]), spacing(s["t_ends"]), s["ray_indices"],
                                  s["num_rays"])
    assert math.isclose(float(loss["unseen_distortion_loss"]), 0.25 * float(dist.mean()), rel_tol=1e-4)


def test_the_depth_smoothness_reaches_the_fields_parameters():
    model = make_model(BallField(), unseen_patches=4)
    region = model.settings.region
    model.field = field = model._make_field(region, float((region[1] - region[0]).norm()))  # the hash-grid field
    model.setup_unseen_views(attributes(ring_cameras()))
    model.train()
    torch.manual_seed(5)
    outputs = model.get_outputs(camera_rays(4))
    loss = model.get_loss_dict(outputs, {"image": torch.rand(16, 3)})["depth_smoothness_loss"]
    loss.backward()
    grads = [p.grad for p in field.parameters() if p.grad is not None]
    assert float(loss) > 0 and grads and any(float(g.abs().sum()) > 0 for g in grads)
