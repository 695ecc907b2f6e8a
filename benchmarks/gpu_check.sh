#!/usr/bin/env bash
# GPU check of sgloc_colmap.render: gsplat parity test + benchmarks/render.py on CUDA, < 4 min.
# The device machine has torch+CUDA, nvcc, ninja, numba, pytest, but no gsplat and no network: carry the wheel.
# Prepare once, here, in the repo root (gsplat 1.5.3 is a pure-Python wheel that JIT-compiles its CUDA code):
#   echo /.gpu/ >> .git/info/exclude; mkdir -p .gpu; cp benchmarks/gpu_check.sh .gpu/
#   .venv/bin/pip download --no-deps gsplat==1.5.3 -d .gpu
# Run with the device tool:  command="bash .gpu/gpu_check.sh", carry=[".gpu"], timeout_s=300.
# Results come back in $OUT: pytest.txt, bench.md (also printed).
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/gpu_check}; mkdir -p "$OUT"
if ! python3 -c "import gsplat" 2>/dev/null; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .gpu/gsplat-*.whl || exit 1
  export PYTHONPATH=$PYTHONPATH:/tmp/site
fi
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
python3 -c "import torch, gsplat; print('torch', torch.__version__, 'gsplat', gsplat.__version__)"
# gsplat builds its CUDA extension on first use: Hopper only, all cores.
export TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
t0=$(date +%s)
timeout 150 python3 -c "from gsplat.cuda._backend import _C; assert _C is not None" 2>&1 | tail -3
echo "gsplat CUDA build: $(( $(date +%s) - t0 )) s"
timeout 40 python3 -m pytest tests/test_render.py -q -k gsplat -rs -p no:cacheprovider 2>&1 | tee "$OUT/pytest.txt" | tail -4
timeout 50 python3 -m benchmarks.render --backends torch cuda --repeats 3 --budget 1 --no-jit 2>&1 | tee "$OUT/bench.md"
