# Training speed, baseline (e0d4947, the branch point) vs this branch, alternating, 400 steps of the main job.
B=/work/main/.venv/bin
cd /tmp/eco
for rep in 1 2; do
  for tree in base branch; do
    if [ $tree = base ]; then P=/tmp/eco/base; else P=/work/wt-eco; fi
    start=$(date +%s.%N)
    PYTHONPATH=$P $B/ns-train poro-nerfacto --output-dir /tmp/eco/speed --experiment-name $tree --timestamp r$rep \
      --max-num-iterations 400 --steps-per-save 1000 --vis tensorboard > speed_${tree}_$rep.log 2>&1
    end=$(date +%s.%N)
    it=$(grep -a "Trainer.train_iteration:" speed_${tree}_$rep.log | tail -1 | awk '{print $2}')
    echo "$tree rep$rep wall $(echo "$end - $start" | bc) s, Trainer.train_iteration mean $it s"
  done
done
PYTHONPATH=/work/wt-eco $B/python /tmp/eco/eval_cost.py 2>&1 | grep -E "eval_normals|identical"
echo "=== batch3 ==="
export PYTHONPATH=/work/wt-eco
CFG=/tmp/eco/outputs/mic/poro-nerfacto/main/config.yml
t() { local s=$(date +%s.%N); "$@"; local rc=$?; echo "rc=$rc $(echo "$(date +%s.%N) - $s" | bc) s: ${*:1:3}"; }
t $B/ns-render spiral --load-config $CFG --output-path /tmp/eco/final/spiral.mp4 > final_spiral.log 2>&1
t $B/ns-render interpolate --load-config $CFG --output-path /tmp/eco/final/interp.mp4 --pose-source eval > final_interp.log 2>&1
t $B/ns-render dataset --load-config $CFG --output-path /tmp/eco/final/raw --split test --rendered-output-names raw-depth raw-accumulation > final_raw.log 2>&1
t $B/ns-export poisson --load-config $CFG --output-dir /tmp/eco/final/poisson --num-points 100000 --texture-method point_cloud > final_poisson.log 2>&1
t $B/ns-export pointcloud --load-config $CFG --output-dir /tmp/eco/final/pc --num-points 100000 > final_pc.log 2>&1
t $B/python /tmp/eco/raw_path_run.py > final_rawpath.log 2>&1
for f in /tmp/eco/final/spiral.mp4 /tmp/eco/final/interp.mp4; do ffprobe -v error -count_frames -select_streams v:0 -show_entries stream=width,height,nb_read_frames -of csv=p=0 $f; done
ls /tmp/eco/final/raw/test/raw-depth | wc -l; ls /tmp/eco/orbit_raw | wc -l
$B/python -c "
import numpy as np, gzip
d=np.load(gzip.open('/tmp/eco/final/raw/test/raw-depth/r_0.npy.gz')); a=np.load(gzip.open('/tmp/eco/final/raw/test/raw-accumulation/r_0.npy.gz'))
print('raw depth', d.dtype, d.shape, 'opaque depth range', d[a>0.5].min(), d[a>0.5].max(), 'acc range', a.min(), a.max())
o=np.load('/tmp/eco/orbit_raw/depth_00000.npy'); print('orbit raw', o.dtype, o.shape)"
$B/python /tmp/eco/mesh_check.py /tmp/eco/final/poisson/poisson_mesh.ply 2>&1 | tail -1
cd /work/wt-eco && $B/python -m pytest -q tests/test_camera_path.py tests/test_normals.py 2>&1 | tail -3
