#!/usr/bin/env bash
# The accelerator check of the engine issue in one command, for the device machine:
#   bash bench/gpu.sh            (figures under $OUT, else artifacts/gpu)
# It installs nothing from the network (that machine reaches none): its image has JAX with CUDA,
# flax, optax, numpy, scipy, safetensors, tqdm and matplotlib, which is all that the planner and
# the training import; trajgen runs from service/ on PYTHONPATH, without its native kernels (CPU
# kernels, built by `pip install`, not in git). Wheels carried in .whl/ (docs/benchmarks.md,
# "GPU") are installed first, from the folder. Then bench/bench_gpu.py runs once; its gpu.md goes
# into docs/benchmarks.md by hand, with the device named.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-artifacts/gpu}
mkdir -p "$out"
py=${PYTHON:-python3}
export PYTHONUNBUFFERED=1
export PYTHONPATH="$PWD/service${PYTHONPATH:+:$PYTHONPATH}"
if compgen -G ".whl/*.whl" > /dev/null; then
  "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/trajgen-site .whl/*.whl
  export PYTHONPATH="$PYTHONPATH:/tmp/trajgen-site"
fi
{
  nvidia-smi || echo "no nvidia-smi"
  "$py" -c "import jax; print('jax', jax.__version__, jax.devices())"
} > "$out/devices.txt" 2>&1
"$py" bench/bench_gpu.py --out "$out" "$@" 2>&1 | tee "$out/log.txt"
