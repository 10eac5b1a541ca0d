#!/usr/bin/env bash
# Survey-frame training (issue: thin cracks on full frames from more than one camera), in resumable
# chunks that fit a 2-core CPU session. Run from the repository root after `make install`.
# Each step writes <out>/last.pt every epoch; rerun the same command with --resume (segmenter) or
# --resume <out>/last.pt (detector) to continue after an interruption. Times are those measured on the
# project's 2-core CPU with two jobs sharing it (one thread each).
# Data (../shared/data, see its README and terms): paveseg_preview (1280x1080 vehicle-camera frames,
# crack-free frames and class maps of hard negatives; alligator areas ignored), deepcrack, crackforest_cfd,
# crack500_448, uav_crack_kaggle. nha12d_dev is validation only: never pass it to --data.
set -euo pipefail
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
export OMP_NUM_THREADS=1
# paveseg_preview:train is listed several times: 60 frames, one native window each per listing per epoch.
PAVE="paveseg_preview:train paveseg_preview:train paveseg_preview:train"

# 1. Detector at its slice scale: random 448-px windows of the survey frames at their own resolution
#    (--crop 448, the sliced detector's tile), from the shipped detector; crack-free frames and class-map
#    negatives come with the data, painted markings and crack-free windows are added. Every epoch is kept
#    (--keep-epochs) so one can be chosen on full frames afterwards. About 3 min an epoch on one thread.
$PY -m crackess train detector --data $PAVE deepcrack:train crackforest_cfd crack500_448:train \
    uav_crack_kaggle:train uav75:train --val deepcrack:val --imgsz 320 --epochs 10 --batch 8 --lr 0.001 \
    --warmup-steps 20 --threads 1 --weights crackess/weights/detector.pt --negatives 0.3 --markings 0.3 \
    --crop 448 --keep-epochs --out $RUNS/det_pave --no-progress
# 1b. 14 more epochs with the survey frames weighted higher (5 listings). About 4 min an epoch.
$PY -m crackess train detector --data $PAVE paveseg_preview:train paveseg_preview:train deepcrack:train \
    crackforest_cfd crack500_448:train uav_crack_kaggle:train --val deepcrack:val --imgsz 320 --epochs 14 \
    --batch 8 --lr 0.001 --warmup-steps 20 --threads 1 --weights $RUNS/det_pave/epoch_10.pt --negatives 0.3 \
    --markings 0.3 --crop 448 --keep-epochs --out $RUNS/det_pave2 --no-progress

# 2. Segmenter and head for thin cracks at native scale: 256-px windows of the frames at their own scale,
#    survey frames twice, alligator areas out of the loss, crack-free boxes 15 %, SAM's error-point rounds.
#    About 20 min an epoch on one thread. Run in chunks of 2 epochs: raise --epochs and add --resume.
$PY -m crackess train segmenter --data paveseg_preview:train paveseg_preview:train deepcrack:train \
    crackforest_cfd crack500_448:train --val deepcrack:val --max-val 40 --out $RUNS/seg_thin \
    --checkpoint crackess/weights/segmenter.pt --hr-head --hr-checkpoint crackess/weights/hr_head.pt \
    --mode full --img-size 256 --native-crops --point-rounds 3 --point-prompts 4 --negatives 0.15 \
    --epochs 2 --batch-size 4 --lr 1e-4 --no-progress

# 2b. The mask-quality score that drops boxes on no crack, for the detector and segmenter of the folder given
#     (default: the shipped ones): the chain runs once over the frames (about 30 min on one thread for these
#     sets), the tiles are cached in $RUNS/score/cache, then 12 epochs of about 2 min; min_mask_score is chosen
#     on held-out training frames. Rerun with --resume after an interruption.
$PY -m crackess train mask-score --data paveseg_preview:train deepcrack:train crack500_448:train crackforest_cfd \
    uav_crack_kaggle:train --val nha12d_dev:val paveseg_preview:val --out $RUNS/score --threads 1 --no-progress

# 3. Choose on self-prompted full frames, never on windows: pack each candidate and compare, e.g.
#    $PY -m crackess weights pack --segmenter $RUNS/seg_thin/last.pt --hr-head $RUNS/seg_thin/hr_head_last.pt \
#        --kernel-head crackess/weights/kernel_head.pt --detector $RUNS/det_pave2/epoch_N.pt --conf 0.1 \
#        --tile 448 --mask-threshold 1.0 --mask-score $RUNS/score/mask_score.pt --out $RUNS/w_candidate
#    $PY -m crackess bench variants --weights $RUNS/w_candidate --data nha12d_dev:val --prompts detector gt \
#        --points 0 4 --json $RUNS/nha.json
#    $PY -m crackess bench variants --weights $RUNS/w_candidate --data paveseg_preview:val --prompts detector gt \
#        --points 0 4 --conf 0.1 0.2 --json $RUNS/pave.json
