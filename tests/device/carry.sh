# Build, from this checkout's .venv, what the device runs carry (the device has Python 3.12, numpy, torch, OpenCV,
# scikit-image; not mrcal, warp, pyrender, kornia nor the GL loader). Run once from the repository root after
# `uv sync --all-groups --all-extras` (and once a CPU run of the vitreous has filled warp's kernel cache, for .devB):
#   bash tests/device/carry.sh
# Makes (all ignored through .git/info/exclude; one call carries at most 64 MiB):
#   .devM/mrcal.tar.xz      mrcal, its libraries, numpysane, gnuplotlib (about 13 MB)
#   .devR/py.tar.xz         pyrender, pyglet, PyOpenGL, trimesh, kornia, mcap and the rest the benchmarks import (15 MB)
#   .devR/lib/              the GL vendor-neutral loader (libEGL, libOpenGL, libGL, libGLdispatch...: the device's
#                           driver brings its vendor library, not these)
#   .devA/part00, .devB/part01   warp, xz-compressed and split in two (about 51 MB each), and .devB/warpcache
# Then: run with carry [".devM", ".devR"] and `bash tests/device/gpu_run.sh` (tracking, render, slit lamp); for the
# vitreous, two calls within the machine's 30 s idle time: carry [".devA"] `cp .devA/part00 /tmp/part00`, then carry
# [".devB"] `bash tests/device/vitreous_cuda.sh`.
set -euo pipefail
SP=.venv/lib/python3.12/site-packages
[ -d "$SP" ] || { echo "carry.sh: no $SP (run uv sync first)" >&2; exit 2; }
mkdir -p .git/info .devM .devR/lib .devA .devB
for d in .devM/ .devR/ .devA/ .devB/; do grep -qxF "$d" .git/info/exclude 2>/dev/null || echo "$d" >> .git/info/exclude; done
tar -C "$SP" -cf - --exclude=__pycache__ mrcal mrcal.libs numpysane.py numpysane_pywrap.py pywrap-templates \
    gnuplotlib.py | xz -T2 -6 > .devM/mrcal.tar.xz
tar -C "$SP" -cf - --exclude=__pycache__ --exclude=tests OpenGL cobs crc freetype freetype_py.libs kornia kornia_rs \
    mcap pyglet pyrender shapely shapely.libs trimesh serial rich markdown_it mdurl pygments zstandard lz4 \
    | xz -T2 -6 > .devR/py.tar.xz
for f in libEGL.so.1 libGLdispatch.so.0 libOpenGL.so.0 libGL.so.1 libGLX.so.0 libGLESv2.so.2; do
    cp -L "/usr/lib/x86_64-linux-gnu/$f" .devR/lib/
done
tmp=$(mktemp -d)
(cd "$SP" && tar -cf - --exclude=warp/tests --exclude=warp/examples --exclude=__pycache__ warp warp_lang-*.dist-info) \
    | xz -T2 -6 > "$tmp/warp.tar.xz"
split -n 2 -d "$tmp/warp.tar.xz" "$tmp/part" && mv "$tmp/part00" .devA/ && mv "$tmp/part01" .devB/ && rm -r "$tmp"
if [ -d "$HOME/.cache/warp" ]; then rm -rf .devB/warpcache && cp -r "$HOME/.cache/warp" .devB/warpcache; fi
du -sh .devM .devR .devA .devB
