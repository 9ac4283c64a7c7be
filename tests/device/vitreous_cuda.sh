# The vitreous on the device: the CUDA benchmark (ocusim.bench.vitreous) and the tick's profile
# (vitreous_profile.py), JSON in $OUT. The device has no warp-lang and one call carries at most 64 MiB, so warp
# travels in two parts over two calls (the machine keeps the first while warm: 30 s); tests/device/carry.sh builds
# them (.devA/part00, .devB/part01 and warp's kernel cache .devB/warpcache).
# Call 1 (carry .devA): cp .devA/part00 /tmp/part00
# Call 2 (carry .devB), within 30 s: bash tests/device/vitreous_cuda.sh
# The kernel cache carried in .devB spares compiling the CPU kernels there (the agreement checks use them).
set -o pipefail
cat /tmp/part00 .devB/part01 > /tmp/w.tar.xz && mkdir -p /tmp/site && tar -xJf /tmp/w.tar.xz -C /tmp/site || exit 3
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=$PWD/.devB/warpcache/1.19.0
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
timeout "${BENCH_S:-150}" python3 -c "
import json, sys
from ocusim.bench import run
print(json.dumps(run('vitreous', False, 'cuda', lambda m: print(m, file=sys.stderr, flush=True))))
" > "$OUT/bench.json" 2> "$OUT/bench.log"
tail -c 1500 "$OUT/bench.log"; tail -c 2500 "$OUT/bench.json"
timeout "${PROFILE_S:-60}" python3 tests/device/vitreous_profile.py cuda 128 > "$OUT/profile.json" 2> "$OUT/profile.log"
tail -c 3000 "$OUT/profile.log"
