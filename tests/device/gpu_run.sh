# Device run (carry [".devM", ".devR"], built by tests/device/carry.sh): tracking on CUDA, the render benchmark and
# the slit-lamp view through EGL, their JSON and logs in $OUT. STAGES="track render laser" (the default) picks them;
# TRACK_N exposures (400: 3 GB of pinned frames), TRACK_S / RENDER_S / LASER_S their time limits, s.
# STAGES="live" adds `ocusim bench live --device cuda` (issue 15's H100 figure: 1280x1024, the membrane on CUDA), which
# needs warp: two calls before, carry [".devA"] `cp .devA/part00 /tmp/`, then carry [".devB"] `cp .devB/part01 /tmp/`
# (each within the machine's 30 s idle time); LIVE_S its time limit.
set -o pipefail
mkdir -p /tmp/site && tar -xJf .devR/py.tar.xz -C /tmp/site && tar -xJf .devM/mrcal.tar.xz -C /tmp/site || exit 3
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 LD_LIBRARY_PATH=$PWD/.devR/lib:${LD_LIBRARY_PATH:-}
export PYOPENGL_PLATFORM=egl PYGLET_HEADLESS=true
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader; nproc
ls /usr/share/glvnd/egl_vendor.d/ 2>&1
python3 -c "import torch, kornia, pyrender, mrcal; print('imports ok', torch.__version__, kornia.__version__)" 2>&1 | tail -3
for s in ${STAGES:-track render laser}; do
  case $s in
    track) timeout ${TRACK_S:-150} python3 tests/device/track_gpu.py ${TRACK_N:-400} > $OUT/track.json 2> $OUT/track.log; echo "track rc=$?"; tail -c 1500 $OUT/track.json;;
    render) timeout ${RENDER_S:-300} python3 tests/device/render_gpu.py > $OUT/render.json 2> $OUT/render.log; echo "render rc=$?"; tail -c 600 $OUT/render.log;;
    live) if [ ! -d /tmp/site/warp ]; then
            cat /tmp/part00 /tmp/part01 > /tmp/w.tar.xz && tar -xJf /tmp/w.tar.xz -C /tmp/site || { echo "live: no warp parts in /tmp"; continue; }
          fi
          timeout ${LIVE_S:-200} python3 -c "
import json, sys
from ocusim.bench import run
print(json.dumps(run('live', False, 'cuda', lambda m: print(m, file=sys.stderr, flush=True))))
" > $OUT/live.json 2> $OUT/live.log; echo "live rc=$?"; tail -c 1500 $OUT/live.log; tail -c 3000 $OUT/live.json;;
    laser) timeout ${LASER_S:-150} python3 tests/device/laser_view_gpu.py > $OUT/laser.json 2> $OUT/laser.log; echo "laser rc=$?"; tail -c 600 $OUT/laser.log; tail -c 1500 $OUT/laser.json;;
  esac
done
