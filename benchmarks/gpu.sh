#!/usr/bin/env bash
# The GPU rows of the benchmark suite, on a Linux machine with an NVIDIA GPU and this
# repository checked out: batched PCR at nc = 15 (pcr_throughput), the exact PGR at
# nc = 12 and 15 and H2 at nc = 15 (pgr_scaling, which also times H1 and H2 at both), and
# `jaxgrasp score` of the example databases (db_scoring, small databases).
#
#   bash benchmarks/gpu.sh            # about 8 minutes at most, every step under a timeout
#
# Creates a virtual environment (.venv-gpu, kept for a rerun), installs jaxgrasp with
# `pip install -e .` and the CUDA build of the same JAX version as the CPU measurements
# (JAX_VERSION, default 0.10.2): jax[cuda13] where the driver is >= 580, else jax[cuda12]
# (>= 525), as the JAX installation guide requires. Results and the log go to
# benchmarks/results/gpu/ (one folder per part, so that a part cut off by its timeout
# leaves the others' tables; the log keeps every row printed before a cut).
#
# jaxgrasp's XLA flags (jaxgrasp/_config.py) are harmless here: the --xla_cpu_* flags are
# read by the CPU compiler only and --xla_force_host_platform_device_count sets the number
# of host (CPU) devices only; the CUDA plugin of the same JAX version knows them all (one
# XLA flag registry), and jaxgrasp's devices= default counts the default backend's devices,
# i.e. the GPUs. The device check below prints both.
set -euo pipefail
cd "$(dirname "$0")/.."

budget=${GPU_BENCH_SECONDS:-480}
start=$SECONDS
left() { echo $(( budget - (SECONDS - start) )); }
# run a step under min(cap, time left) seconds; a step cut off is reported, not fatal
step() {
    local cap=$1; shift
    local t; t=$(left)
    (( t > cap )) && t=$cap
    if (( t < 10 )); then echo "== skipped (time budget spent): $*"; return 0; fi
    echo "== [$(( SECONDS - start )) s] $* (timeout ${t} s)"
    local rc=0
    timeout -k 10 "$t" "$@" || rc=$?
    if (( rc == 124 || rc == 137 )); then echo "== cut off after ${t} s: $*"
    elif (( rc != 0 )); then echo "== failed (exit $rc): $*"; fi
    return 0
}

OUT=benchmarks/results/gpu
mkdir -p "$OUT"
exec > >(tee "$OUT/gpu.log") 2>&1

echo "== nvidia-smi"
if ! timeout 30 nvidia-smi; then
    echo "no NVIDIA GPU or driver (nvidia-smi failed)"; exit 1
fi
driver=$(timeout 30 nvidia-smi --query-gpu=driver_version --format=csv,noheader | head -n 1)
major=${driver%%.*}
if (( major >= 580 )); then cuda=cuda13
elif (( major >= 525 )); then cuda=cuda12
else echo "driver $driver: JAX's CUDA wheels need >= 525 (CUDA 12) or >= 580 (CUDA 13)"; exit 1
fi
JAX_VERSION=${JAX_VERSION:-0.10.2}
VENV=${VENV:-.venv-gpu}
echo "== driver $driver: jax[$cuda]==$JAX_VERSION in $VENV"

if [[ ! -x "$VENV/bin/python" ]]; then
    timeout 60 python3 -m venv "$VENV"
fi
# shellcheck disable=SC1091
. "$VENV/bin/activate"
export PIP_DISABLE_PIP_VERSION_CHECK=1
if ! python -c "import jax, jaxgrasp, jax_plugins.xla_${cuda}
assert jax.__version__ == '$JAX_VERSION'" 2>/dev/null; then
    # one resolution: jaxgrasp's dependencies and the CUDA jaxlib of one JAX version
    timeout -k 10 300 python -m pip install --quiet -e . "jax[$cuda]==$JAX_VERSION"
fi

# the GPU is the default backend, or the run stops here instead of timing the CPU
export JAX_PLATFORMS=cuda,cpu
export PYTHONUNBUFFERED=1
echo "== devices"
timeout -k 10 120 python - <<'EOF'
import os

import jaxgrasp  # noqa: F401  (sets jaxgrasp's XLA flags before the backends start)
import jax

print("jax", jax.__version__, "default backend", jax.default_backend())
print("jax.devices():", jax.devices())
print("host (CPU) devices:", len(jax.devices("cpu")), "XLA_FLAGS:", os.environ.get("XLA_FLAGS"))
assert jax.default_backend() == "gpu", "JAX did not start its CUDA backend"
EOF

echo "== expected (CPU, README): syngrasp exact nc = 12 58.430776 [3,1,1,3,2,2,2,2,3,3,3,3],"
echo "   nc = 15 57.445143 [3,1,3,1,3,3,3,2,2,3,2,3,3,3,3], both CONVERGED"
step 120 python benchmarks/run.py --only pcr_throughput --out "$OUT/pcr_throughput"
step 150 python benchmarks/run.py --only pgr_scaling --nc 12 --out "$OUT/pgr_nc12"
# jaxgrasp score on the two example databases (small ones: the rows take a compile each)
step 100 python benchmarks/db_scoring.py --quick --out "$OUT/db_scoring"
step 100000 python benchmarks/run.py --only pgr_scaling --nc 15 --repeats 1 --out "$OUT/pgr_nc15"
echo "== done in $(( SECONDS - start )) s; tables in $OUT/*/"
