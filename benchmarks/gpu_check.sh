#!/usr/bin/env bash
# The GPU check: one script, at most 8 minutes, that sets up Python, runs the `gpu` tests,
# paper_scale.py --device cuda --steps 3 and its measured utilization (counted FLOPs ÷ step
# time ÷ the card's peak, per phase), the renderer and Poisson benchmarks on CUDA, and
# writes their logs, JUnit XML and JSON under OUTDIR.
#
#   benchmarks/gpu_check.sh OUTDIR                 # on the GPU machine, from the repository root
#   benchmarks/gpu_check.sh --dry-run OUTDIR       # print the steps and their time boxes only
#   DEVICE=cpu benchmarks/gpu_check.sh OUTDIR      # the same steps on the CPU at tiny sizes
#   benchmarks/gpu_check.sh --download-wheels DIR  # where a registry is reachable: the wheels (about 26 MB)
#                                                  # (CPython 3.12, x86-64) a CUDA image lacks
#
# Python: $PYTHON if set; else the first of python3 / python whose torch sees CUDA (the
# image's own build), in a virtual environment with the system's packages so that nothing
# is installed into the image; else a fresh virtual environment with torch 2.x from PyPI
# (its Linux wheels are the CUDA builds). Missing packages come from $WHEELS (default
# .whl, see --download-wheels) without a registry, else `pip install -e '.[dev]'` and
# cholespy from PyPI; the project itself is used from src/ (PYTHONPATH).
#
# Each step runs under `timeout` inside what is left of BUDGET_S (default 470 s), so the
# whole script ends within 8 minutes; OUTDIR/status.txt lists each step's exit status
# (124: its time box ran out) and OUTDIR/gpu_check.log the timeline.
set -u -o pipefail

usage() { sed -n '2,11p' "$0" >&2; exit 2; }
DRY=0
WHEEL_PACKAGES=(
  "cholespy==2.2.0" "diffusers==0.43.0" "PyMCubes==0.1.6" "fast_simplification==0.2.0"
  "trimesh==5.2.5" "xatlas==0.0.11" "deodr==0.2.3" "transformers==5.27.1"
)

if [[ "${1:-}" == "--download-wheels" ]]; then
  [[ $# -eq 2 ]] || usage
  mkdir -p "$2"
  platforms=()
  for n in 17 27 28 31 34 35; do platforms+=(--platform "manylinux_2_${n}_x86_64"); done
  exec python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
    --implementation cp "${platforms[@]}" --platform manylinux2014_x86_64 -d "$2" "${WHEEL_PACKAGES[@]}"
fi
if [[ "${1:-}" == "--dry-run" ]]; then DRY=1; shift; fi
[[ $# -eq 1 ]] || usage

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT" || exit 1
OUT=$(mkdir -p "$1" && cd "$1" && pwd) || exit 1
DEVICE=${DEVICE:-cuda}
BUDGET_S=${BUDGET_S:-470}
WHEELS=${WHEELS:-$ROOT/.whl}
VENV=${VENV:-/tmp/textmesh4d-gpu-venv}
START=$SECONDS
: >"$OUT/status.txt"

log() { echo "[gpu_check +$((SECONDS - START))s] $*" | tee -a "$OUT/gpu_check.log" >&2; }

# step NAME SECONDS COMMAND...: run COMMAND under timeout, at most SECONDS and at most what
# the budget has left; its output goes to OUTDIR/NAME.log.
step() {
  local name=$1 box=$2
  shift 2
  local left=$((BUDGET_S - (SECONDS - START)))
  ((box > left)) && box=$left
  if ((box < 5)); then
    log "$name: skipped, the budget is spent"
    echo "$name skipped" >>"$OUT/status.txt"
    return 0
  fi
  if ((DRY)); then
    log "$name (at most ${box}s): $*"
    echo "$name dry-run" >>"$OUT/status.txt"
    return 0
  fi
  log "$name: started (at most ${box}s)"
  timeout -k 5 "$box" "$@" >"$OUT/$name.log" 2>&1
  local rc=$?
  log "$name: exit status $rc"
  echo "$name $rc" >>"$OUT/status.txt"
  return 0
}

# ---------------------------------------------------------------- Python and packages
cuda_python() {
  local py
  for py in python3 python; do
    if command -v "$py" >/dev/null && "$py" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)' 2>/dev/null; then
      command -v "$py"
      return 0
    fi
  done
  return 1
}

setup_python() {
  if [[ -n "${PYTHON:-}" ]]; then
    PY=$PYTHON
  elif [[ "$DEVICE" == cpu && -x "$ROOT/.venv/bin/python" ]]; then
    PY=$ROOT/.venv/bin/python
  else
    local base
    if base=$(cuda_python); then
      "$base" -m venv --system-site-packages "$VENV" || return 1
    else
      python3 -m venv "$VENV" || return 1
      timeout 240 "$VENV/bin/python" -m pip install -q "torch>=2.1,<2.15" || return 1
    fi
    PY=$VENV/bin/python
  fi
  if [[ -d "$WHEELS" ]] && compgen -G "$WHEELS/*.whl" >/dev/null; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile "$WHEELS"/*.whl || return 1
  fi
  if ! "$PY" -c 'import cholespy, diffusers, mcubes, fast_simplification' 2>/dev/null; then
    timeout 150 "$PY" -m pip install -q -e '.[dev]' cholespy || return 1
  fi
  "$PY" - <<'EOF'
import cholespy, diffusers, mcubes, fast_simplification, torch
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
if torch.cuda.is_available():
    print("device", torch.cuda.get_device_name(0))
EOF
}

if ((DRY)); then
  PY=${PYTHON:-python3}
  log "python: ${PYTHON:-the CUDA python3, or a fresh venv} (dry run: nothing installed)"
else
  log "setting up Python (device $DEVICE)"
  if ! setup_python >"$OUT/setup.log" 2>&1; then
    log "setup failed (see setup.log)"
    echo "setup 1" >>"$OUT/status.txt"
    exit 1
  fi
  echo "setup 0" >>"$OUT/status.txt"
  log "python: $PY; $(tail -n 2 "$OUT/setup.log" | tr '\n' ' ')"
  "$PY" -c 'import torch; torch.cuda.is_available() and print(torch.cuda.get_device_name(0))' \
    >"$OUT/device.txt" 2>&1
  command -v nvidia-smi >/dev/null && nvidia-smi >>"$OUT/device.txt" 2>&1
fi
export PYTHONPATH="$ROOT/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1

# ---------------------------------------------------------------- the checks
if [[ "$DEVICE" == cpu ]]; then
  PRESET=cpu-tiny STEPS=1 QUICK_RENDER=(--faces 10000 --resolutions 128 --batches 1 --repeats 1)
else
  PRESET=paper-rehearsal STEPS=3 QUICK_RENDER=(--quick)
fi
step gpu_tests 120 "$PY" -m pytest -q -m gpu -p no:cacheprovider --junitxml="$OUT/gpu_tests.xml" \
  tests/test_gpu.py tests/test_render_renderer.py tests/test_geometry_poisson.py
step paper_scale 220 "$PY" benchmarks/paper_scale.py --device "$DEVICE" --preset "$PRESET" \
  --steps "$STEPS" --json "$OUT/paper_scale.json"
# counted FLOPs ÷ the measured step times ÷ the card's dense peak, per phase
step utilization 30 "$PY" benchmarks/paper_scale.py --utilization "$OUT/paper_scale.json" \
  --json "$OUT/utilization.json"
step render 50 "$PY" benchmarks/render.py --device "$DEVICE" "${QUICK_RENDER[@]}" --no-deodr \
  --clock wall --json "$OUT/render.json"
step poisson 40 "$PY" benchmarks/poisson.py --quick --device "$DEVICE" --force \
  --json "$OUT/poisson.json"
log "done in $((SECONDS - START))s; statuses: $(tr '\n' ' ' <"$OUT/status.txt")"
