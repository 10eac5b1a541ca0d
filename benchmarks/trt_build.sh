#!/usr/bin/env bash
# Build TensorRT engines from a crackess single-graph export, on the target device (e.g. a Jetson Orin Nano
# with JetPack's trtexec at /usr/src/tensorrt/bin/trtexec). Engines are specific to the GPU and TensorRT
# version that built them: build on the Orin itself.
#
#   benchmarks/trt_build.sh GRAPH.onnx [fp16|int8|fp32] [CALIB_DIR]
#
# fp16 (default): half-precision kernels where TensorRT finds them faster, fp32 elsewhere.
# int8: INT8 with entropy calibration on the images of CALIB_DIR (any size: each is resized to the graph's
# input), FP16 elsewhere. It runs benchmarks/trt_int8.py, which needs TensorRT's Python package (on a
# Jetson it comes with JetPack); trtexec then only times the engine.
set -euo pipefail

graph=${1:?usage: trt_build.sh GRAPH.onnx [fp16|int8|fp32] [CALIB_DIR]}
mode=${2:-fp16}
calib_dir=${3:-}
trtexec=${TRTEXEC:-$(command -v trtexec || echo /usr/src/tensorrt/bin/trtexec)}
engine=${graph%.onnx}.${mode}.engine
# Orin Nano has 8 GB shared between CPU and GPU: give the builder at most 2 GB of workspace.
common=(--onnx="$graph" --saveEngine="$engine" --memPoolSize=workspace:2048 --builderOptimizationLevel=3
        --skipInference --verbose)

case "$mode" in
  fp32) "$trtexec" "${common[@]}" ;;
  fp16) "$trtexec" "${common[@]}" --fp16 ;;
  int8)
    [[ -n "$calib_dir" ]] || { echo "int8 needs CALIB_DIR (a folder of inspection images)" >&2; exit 2; }
    python "$(dirname "$0")/trt_int8.py" "$graph" "$calib_dir" --engine "$engine" --cache "${graph%.onnx}.calib" ;;
  *) echo "mode must be fp16, int8 or fp32, got $mode" >&2; exit 2 ;;
esac
echo "engine: $engine"
# Timing on the device (random input; the graph has one static input 'image' (1, 3, H, W)):
echo "time it with: $trtexec --loadEngine=$engine --useSpinWait --avgRuns=20"
