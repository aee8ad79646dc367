"""Normals at the expected termination point: exact gradient vs central differences (step h), against the normals of
the rendered depth map; 5 test views of the README run."""
import torch
from pathlib import Path
from nerfstudio.utils.eval_utils import eval_setup
from poro_nerfstudio.rendering.normals import central_difference_gradients, surface_normals
import os  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in
_, pipeline, _, _ = eval_setup((WORK / "outputs/mic/poro-nerfacto/main/config.yml"), test_mode="test")
model = pipeline.model
model.config.eval_normals = False
cams = pipeline.datamanager.eval_dataset.cameras
field = model.field
variants = {"exact": field.logit_gradients}
for mult in (0.5, 1, 2, 4, 8):
    variants[f"h={mult}*delta0"] = (lambda m: (lambda x: central_difference_gradients(field.logits, x, m * model.delta0)))(mult)
res = {k: [] for k in variants}
for ci in range(0, 25, 5):
    cam = cams[ci:ci+1]
    with torch.no_grad():
        out = model.get_outputs_for_camera(cam)
    H, W = out["depth"].shape[:2]
    rb = cam.generate_rays(camera_indices=0)
    pts = rb.origins + rb.directions * out["depth"]
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]; dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    dn = torch.nn.functional.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    a = out["accumulation"][..., 0] > 0.95
    mask = a[1:-1, 1:-1] & a[1:-1, 2:] & a[1:-1, :-2] & a[2:, 1:-1] & a[:-2, 1:-1]
    dd = out["depth"][..., 0]
    jump = torch.maximum((dd[1:-1, 2:] - dd[1:-1, :-2]).abs(), (dd[2:, 1:-1] - dd[:-2, 1:-1]).abs())
    mask &= jump < 4 * model.delta0
    o, d = rb.origins.reshape(-1, 3), rb.directions.reshape(-1, 3)
    for name, fn in variants.items():
        nrm = surface_normals(fn, o, d, out["depth"].reshape(-1, 1), out["accumulation"].reshape(-1, 1)).reshape(H, W, 3) * 2 - 1
        cos = (nrm[1:-1, 1:-1] * dn).sum(-1).abs()[mask]
        res[name].append(torch.rad2deg(torch.arccos(cos.clamp(0, 1))))
print("pixels compared:", sum(len(x) for x in res["exact"]))
for name, v in res.items():
    v = torch.cat(v)
    print(f"| {name} | {v.median():.1f} | {v.quantile(0.75):.1f} | {100*(v<20).float().mean():.1f}% |")
