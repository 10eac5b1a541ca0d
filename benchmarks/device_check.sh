#!/usr/bin/env bash
# The CUDA checks and timings of the frame-rate work, in one run of at most 9 minutes on a GPU machine
# (each step stops at its own limit: 30 + 150 + 60 + 300 s).
#
#   python -m benchmarks.device_pack          # where the data is: the frames below, into .device/
#   bash benchmarks/device_check.sh [OUT]     # on the GPU machine, in a copy of the checkout with .device/
#
# The GPU machine needs python with a CUDA build of torch, numpy, opencv-python-headless, pillow, onnx,
# onnxruntime, tqdm and pytest (nothing is installed or downloaded here). In order, each step with its own
# time limit, a failed step not stopping the next:
#   1. what the machine is: GPU, driver, versions, ONNX Runtime's providers;
#   2. the device tests on cuda: the pipeline, the tensor CMRM against the reference, the graph against
#      eager (pytest -k cuda);
#   3. crackess bench cmrm --device cuda: the tensor CMRM on the GPU against the OpenCV reference;
#   4. crackess bench speed --device cuda: eager pipelines, UNet-VGG16 and the segmenters on the GPU, and
#      the graph in an ONNX Runtime CUDA session where this onnxruntime has CUDAExecutionProvider (else the
#      graph rows are left out and the log says why).
# Everything lands in OUT (default $OUT, else out/device): log.txt, cmrm_cuda.json and speed_cuda.json
# (with a PNG each). Copy the two reports into benchmarks/results/ and run benchmarks/make_results.py.
#
# CHECK_DEVICE=cpu CHECK_QUICK=1 runs the same steps on the CPU in the benchmarks' quick configuration: a
# rehearsal of the script on a machine without a GPU (its numbers mean nothing).
set -u
cd "$(dirname "$0")/.."
out=${1:-${OUT:-out/device}}
mkdir -p "$out"
log="$out/log.txt"
: >"$log"
pack=$(realpath -m "${CHECK_PACK:-.device}")/shared     # CHECK_PACK: a pack elsewhere than .device
if [[ ! -d $pack/data ]]; then
  echo "no $pack/data: run 'python -m benchmarks.device_pack' where the data is, and copy .device/ along" | tee -a "$log" >&2
  exit 2
fi
export CRACKESS_SHARED=$pack CRACKESS_DATA=$pack/data PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
export PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
py=${PYTHON:-python3}
dev=${CHECK_DEVICE:-cuda}
quick=()
[[ -n ${CHECK_QUICK:-} ]] && quick=(--quick)

step() {  # step NAME SECONDS COMMAND...: run it with a time limit, its output into the log
  local name=$1 limit=$2 t0=$SECONDS rc
  shift 2
  echo "=== $name: $*" >>"$log"
  timeout "$limit" "$@" >>"$log" 2>&1
  rc=$?
  echo "=== $name: exit $rc after $((SECONDS - t0)) s$([[ $rc == 124 ]] && echo " (stopped at its $limit s limit)")" \
    | tee -a "$log"
}

step machine 30 bash -c "nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv; $py - <<'EOF'
import onnxruntime, torch
print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else '-')
print('onnxruntime', onnxruntime.__version__, 'providers', onnxruntime.get_available_providers())
EOF"

if [[ $dev == cuda* ]] && ! "$py" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)"; then
  echo "torch sees no CUDA device here: nothing to check" | tee -a "$log" >&2
  exit 2
fi

step tests 150 "$py" -m pytest -q -p no:cacheprovider -k "${dev%%:*}" \
  tests/pipeline/test_pipeline.py tests/refine/test_cmrm_agreement.py tests/export/test_pipeline_graph.py

step bench_cmrm 60 "$py" -m crackess bench cmrm --batch 16 --size 256 --device "$dev" --threads 1 --repeats 7 \
  --warmup 2 "${quick[@]}" --json "$out/cmrm_${dev%%:*}.json"

speed_args=(--device "$dev" --threads 2 "${quick[@]}" --json "$out/speed_${dev%%:*}.json")
if [[ $dev == cpu ]]; then
  speed_args+=(--skip memory allocator ort_session graph_chunks)
elif "$py" -c "import onnxruntime as o, sys; sys.exit(0 if 'CUDAExecutionProvider' in o.get_available_providers() else 1)"; then
  speed_args+=(--ort-provider cuda)
else
  echo "this onnxruntime has no CUDAExecutionProvider: the graph rows are left out (they need onnxruntime-gpu)" \
    | tee -a "$log"
  speed_args+=(--skip ort)
fi
step bench_speed 300 "$py" -m crackess bench speed "${speed_args[@]}"
