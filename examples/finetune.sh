#!/usr/bin/env bash
# ConvLoRA fine-tuning of the official EdgeSAM weights on one dataset, then evaluation.
# Usage: examples/finetune.sh edge_sam.pth [dataset]
set -euo pipefail
ckpt=${1:?path to edge_sam.pth}
set=${2:-uav_crack_kaggle}
crackess train segmenter --checkpoint "$ckpt" --data "$set:train" --val "$set:val" --out "runs/$set-lora8" \
    --rank 8 --epochs 100 --batch-size 4 --lr 1e-4
crackess eval --segmenter "runs/$set-lora8/best.pt" --data "$set:val" --json "runs/$set-lora8/eval.json"
