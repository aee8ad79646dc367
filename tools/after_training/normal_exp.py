"""Compare normals: analytic logit gradient vs central differences (step h) vs normals of the rendered depth map."""
import torch, numpy as np
from pathlib import Path
from nerfstudio.utils.eval_utils import eval_setup
from poro_nerfstudio import normals as N
torch.manual_seed(0)
_, pipeline, _, _ = eval_setup((WORK / "outputs/mic/poro-nerfacto/main/config.yml"), test_mode="test")
model = pipeline.model
cams = pipeline.datamanager.eval_dataset.cameras
field = model.field
def fd_grad(h):
    def g(x):
        out = torch.zeros_like(x)
        for k in range(3):
            e = torch.zeros(3); e[k] = h
            out[:, k] = (field.logits(x + e) - field.logits(x - e)) / (2 * h)
        return out
    return g
variants = {"analytic": lambda x: field.logit_gradients(x, step=0.0)}
for mult in (0.5, 1, 2, 4, 8):
    variants[f"fd h={mult}*delta0"] = fd_grad(mult * model.delta0)
captured = {}
orig = N.rendered_normals
def capture(lg, positions, weights, ray_indices, num_rays):
    for name, fn in variants.items():
        captured.setdefault(name, []).append(orig(fn, positions, weights, ray_indices, num_rays))
    return captured["analytic"][-1]
N.rendered_normals = capture
import poro_nerfstudio.models.poro_nerfacto as M
import os  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in
M.normals.rendered_normals = capture
res = {k: [] for k in variants}
for ci in range(0, 25, 5):
    captured.clear()
    cam = cams[ci:ci+1]
    with torch.no_grad():
        out = model.get_outputs_for_camera(cam)
    H, W = out["depth"].shape[:2]
    rb = cam.generate_rays(camera_indices=0)
    pts = rb.origins + rb.directions * out["depth"]  # H W 3
    # depth-map normals: cross product of neighbour differences
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]; dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    dn = torch.nn.functional.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    acc = out["accumulation"][1:-1, 1:-1, 0]
    # only pixels whose 4 neighbours are also opaque (no depth discontinuity)
    a = out["accumulation"][..., 0] > 0.95
    mask = a[1:-1, 1:-1] & a[1:-1, 2:] & a[1:-1, :-2] & a[2:, 1:-1] & a[:-2, 1:-1]
    dd = out["depth"][..., 0]
    jump = torch.maximum((dd[1:-1, 2:] - dd[1:-1, :-2]).abs(), (dd[2:, 1:-1] - dd[:-2, 1:-1]).abs())
    mask &= jump < 4 * model.delta0
    for name in variants:
        nrm = torch.cat(captured[name], 0).reshape(H, W, 3) * 2 - 1
        nrm = nrm[1:-1, 1:-1]
        cos = (nrm * dn).sum(-1).abs()[mask]
        res[name].append(torch.rad2deg(torch.arccos(cos.clamp(0, 1))))
print("pixels compared:", sum(len(x) for x in res["analytic"]))
for name, v in res.items():
    v = torch.cat(v)
    print(f"{name:22s} median {v.median():5.1f} deg  p75 {v.quantile(0.75):5.1f}  frac<20deg {(v<20).float().mean():.3f}")
