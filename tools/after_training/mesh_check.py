import sys, numpy as np, open3d as o3d
import os  # noqa: E402
from pathlib import Path  # noqa: E402
WORK = Path(os.environ.get("AFTER_TRAINING_WORK", "."))  # the folder the README run and exports were made in
pc = np.asarray(o3d.io.read_point_cloud(str(WORK / "exp_pc/point_cloud.ply")).points)
lo, hi = np.percentile(pc, 0.5, axis=0), np.percentile(pc, 99.5, axis=0)
print("point cloud 0.5-99.5% box", lo.round(2), hi.round(2))
for f in sys.argv[1:]:
    m = o3d.io.read_triangle_mesh(f)
    v = np.asarray(m.vertices)
    inside = np.all((v > lo - 0.05) & (v < hi + 0.05), axis=1).mean()
    d = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v)).compute_point_cloud_distance(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pc))))
    print(f, "vertices", len(v), "faces", len(m.triangles), "within pc box+0.05: %.3f" % inside, "median dist to pc %.4f, p90 %.4f" % (np.median(d), np.percentile(d, 90)))
