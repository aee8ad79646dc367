import numpy as np, json, torch
from pathlib import Path
from nerfstudio.cameras.camera_paths import get_path_from_json
from nerfstudio.utils.eval_utils import eval_setup
import os  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in

_, pipeline, _, _ = eval_setup((WORK / "outputs/mic/poro-nerfacto/main/config.yml"), test_mode="inference")
cameras = get_path_from_json(json.loads((WORK / "orbit.json").read_text()))
out = (WORK / "orbit_raw"); out.mkdir(parents=True, exist_ok=True)
for i in range(len(cameras)):
    with torch.no_grad():
        outputs = pipeline.model.get_outputs_for_camera(cameras[i : i + 1])
    np.save(out / f"depth_{i:05d}.npy", outputs["depth"].numpy())  # [H, W, 1] float32, distance along the ray
    np.save(out / f"accumulation_{i:05d}.npy", outputs["accumulation"].numpy())
