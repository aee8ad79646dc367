# Training speed, baseline (e0d4947, the branch point) vs this branch, alternating, 400 steps of the main job.
# Usage: BASE_TREE=<checkout of the base commit> BRANCH_TREE=<checkout of the branch> AFTER_TRAINING_WORK=<scratch dir>
#   bash tools/after_training/speed.sh   (ns-train and python from the active venv; the scripts below from BRANCH_TREE)
WORK=${AFTER_TRAINING_WORK:-.}
T=$BRANCH_TREE/tools/after_training
cd "$WORK"
for rep in 1 2; do
  for tree in base branch; do
    if [ $tree = base ]; then P=$BASE_TREE; else P=$BRANCH_TREE; fi
    start=$(date +%s.%N)
    PYTHONPATH=$P ns-train poro-nerfacto --output-dir $WORK/speed --experiment-name $tree --timestamp r$rep \
      --max-num-iterations 400 --steps-per-save 1000 --vis tensorboard > speed_${tree}_$rep.log 2>&1
    end=$(date +%s.%N)
    it=$(grep -a "Trainer.train_iteration:" speed_${tree}_$rep.log | tail -1 | awk '{print $2}')
    echo "$tree rep$rep wall $(echo "$end - $start" | bc) s, Trainer.train_iteration mean $it s"
  done
done
PYTHONPATH=$BRANCH_TREE python $T/eval_cost.py 2>&1 | grep -E "eval_normals|identical"
echo "=== batch3 ==="
export PYTHONPATH=$BRANCH_TREE
CFG=$WORK/outputs/mic/poro-nerfacto/main/config.yml
t() { local s=$(date +%s.%N); "$@"; local rc=$?; echo "rc=$rc $(echo "$(date +%s.%N) - $s" | bc) s: ${*:1:3}"; }
t ns-render spiral --load-config $CFG --output-path $WORK/final/spiral.mp4 > final_spiral.log 2>&1
t ns-render interpolate --load-config $CFG --output-path $WORK/final/interp.mp4 --pose-source eval > final_interp.log 2>&1
t ns-render dataset --load-config $CFG --output-path $WORK/final/raw --split test --rendered-output-names raw-depth raw-accumulation > final_raw.log 2>&1
t ns-export poisson --load-config $CFG --output-dir $WORK/final/poisson --num-points 100000 --texture-method point_cloud > final_poisson.log 2>&1
t ns-export pointcloud --load-config $CFG --output-dir $WORK/final/pc --num-points 100000 > final_pc.log 2>&1
t python $T/raw_path_run.py > final_rawpath.log 2>&1
for f in $WORK/final/spiral.mp4 $WORK/final/interp.mp4; do ffprobe -v error -count_frames -select_streams v:0 -show_entries stream=width,height,nb_read_frames -of csv=p=0 $f; done
ls $WORK/final/raw/test/raw-depth | wc -l; ls $WORK/orbit_raw | wc -l
python -c "
import numpy as np, gzip
d=np.load(gzip.open('$WORK/final/raw/test/raw-depth/r_0.npy.gz')); a=np.load(gzip.open('$WORK/final/raw/test/raw-accumulation/r_0.npy.gz'))
print('raw depth', d.dtype, d.shape, 'opaque depth range', d[a>0.5].min(), d[a>0.5].max(), 'acc range', a.min(), a.max())
o=np.load('$WORK/orbit_raw/depth_00000.npy'); print('orbit raw', o.dtype, o.shape)"
python $T/mesh_check.py $WORK/final/poisson/poisson_mesh.ply 2>&1 | tail -1
cd "$BRANCH_TREE" && python -m pytest -q tests/test_camera_path.py tests/test_normals.py 2>&1 | tail -3
