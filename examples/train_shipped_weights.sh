#!/usr/bin/env bash
# How the weights in crackess/weights/ were made, step by step (CPU, 2 cores; times are those measured,
# with two jobs sharing the cores most of the time). Run from the repository root after `make install`.
# Data: the train splits of crack500_448, uav_crack_kaggle and uav75 in ../shared/data (see its README).
set -euo pipefail
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:-runs}
export OMP_NUM_THREADS=1

# 1. Detector: YOLOv8n from random init at 320 px, boxes derived from the masks (about 70 min + 45 min).
#    The second run (cosine schedule over its 20 epochs) was stopped during epoch 15 for time; its best.pt
#    (best val AP50, epoch 14, step 1302) is shipped. To stop at the same point, kill it after epoch 14.
$PY -m crackess train detector --data crack500_448 uav_crack_kaggle uav75 --val uav_crack_kaggle:val \
    --imgsz 320 --epochs 25 --batch 8 --threads 1 --out $RUNS/det320 --no-progress
$PY -m crackess train detector --data crack500_448 uav_crack_kaggle uav75 --val uav_crack_kaggle:val \
    --imgsz 320 --epochs 20 --batch 8 --lr 0.002 --warmup-steps 20 --threads 1 \
    --weights $RUNS/det320/last.pt --out $RUNS/det320b --no-progress

# 1b. Detector fine-tune (this release): 8 more epochs from step 1's best.pt with CFD added (asphalt roads,
#     like the pavement frames the pipeline is judged on), lr 0.002, validated on 50 crack500_448:val
#     images; about 65 s an epoch on 2 cores, 10 min in all. Its best.pt (epoch 7, AP50 0.451 on those 50
#     images) is shipped. 320 px input on 448-512 px images: the scale of a 448 px sliced-detection tile.
$PY -m crackess train detector --data crack500_448 uav_crack_kaggle uav75 crackforest_cfd \
    --val crack500_448:val --val-limit 50 --imgsz 320 --epochs 8 --batch 8 --lr 0.002 --warmup-steps 20 \
    --threads 2 --weights $RUNS/det320b/best.pt --out $RUNS/det_cfd --no-progress

# 1c. Detector with hard negatives (this release): the sets hold no crack-free image, so the detector had
#     learnt that every tile holds a crack. Two chunks of 15 epochs from 1b: crack-free windows of the
#     images (mirror-tiled to full size, no boxes) and painted road markings (mask cleared under the
#     paint), 30 % each at lr 0.002, then 40 % each at lr 0.001. About 2.3 min an epoch on one thread
#     beside another training job (35 min a chunk). The second chunk's best.pt (epoch 14, AP50 0.622 on the
#     50 crack500_448:val images) is shipped.
$PY -m crackess train detector --data crack500_448 uav_crack_kaggle uav75 crackforest_cfd \
    --val crack500_448:val --val-limit 50 --imgsz 320 --epochs 15 --batch 8 --lr 0.002 --warmup-steps 20 \
    --threads 1 --weights $RUNS/det_cfd/best.pt --negatives 0.3 --markings 0.3 --out $RUNS/det_neg --no-progress
$PY -m crackess train detector --data crack500_448 uav_crack_kaggle uav75 crackforest_cfd \
    --val crack500_448:val --val-limit 50 --imgsz 320 --epochs 15 --batch 8 --lr 0.001 --warmup-steps 20 \
    --threads 1 --weights $RUNS/det_neg/best.pt --negatives 0.4 --markings 0.4 --out $RUNS/det_neg2 --no-progress

# 1d. Detector on survey frames (this release): examples/train_survey.sh steps 1 and 1b (native 448-px windows
#     of the paveseg_preview frames, 10 + 14 epochs from 1c's best.pt, about 85 min on one thread). Epoch 10 of
#     step 1b ($RUNS/det_pave2/epoch_10.pt) is shipped, with confidence 0.15 (crackess/weights/MODEL_CARD.md).

# 2. Segmenter: EdgeSAM from random init (no pretrained EdgeSAM exists offline), the whole model, 256 px,
#    box prompts. Launched for 30 epochs and stopped after 14 for time (about 5 min an epoch); best.pt is
#    the epoch with the best val Dice. The learning-rate schedule is per-step Adam without decay, so
#    stopping early leaves the same weights as a 14-epoch run.
$PY -m crackess train segmenter --data crack500_448:train uav_crack_kaggle:train uav75:train \
    --val uav_crack_kaggle:val --max-val 40 --out $RUNS/seg256 --mode full --img-size 256 \
    --epochs 14 --batch-size 4 --lr 5e-4 --no-progress

# 3. Point prompts: prompt encoder + decoder only, boxes plus 1..6 sampled points on half the samples, so
#    the decoder learns the prompts CMRM gives it (about 3 min an epoch).
$PY -m crackess train segmenter --data crack500_448:train uav_crack_kaggle:train uav75:train \
    --val uav_crack_kaggle:val --max-val 40 --out $RUNS/segpts --checkpoint $RUNS/seg256/best.pt \
    --mode decoder --point-prompts 6 --img-size 256 --epochs 4 --batch-size 4 --lr 2e-4 --no-progress

# 3b. Native scale, points and the high-resolution head (thin cracks on full frames). The pipeline
#     segments frames in native-scale 256 px tiles, so the segmenter is fine-tuned on 256 px windows cut
#     at the images' own scale (jittered 0.75..1.33), with SAM's interactive prompting: a box, then 3
#     rounds each adding a point from the previous mask's error. The high-resolution mask head and its
#     point maps (crackess/segment/hr_head.py) train with it. Train sets plus CFD (asphalt, like the
#     pavement frames the pipeline is judged on; the validation frames are never trained on). Two chunks: the first epoch without
#     point maps (about 12 min), then 5 epochs with them (about 7 min each on 2 uncontended cores).
#     Each chunk resumes with --resume after an interruption.
$PY -m crackess train segmenter --data crack500_448:train uav_crack_kaggle:train uav75:train crackforest_cfd \
    --val crack500_448:val --max-val 40 --out $RUNS/seg_native_e1 --checkpoint $RUNS/seg256/best.pt \
    --mode full --img-size 256 --native-crops --point-rounds 3 --point-prompts 4 --hr-head \
    --epochs 1 --batch-size 4 --lr 2e-4 --no-progress
$PY -m crackess train segmenter --data crack500_448:train uav_crack_kaggle:train uav75:train crackforest_cfd \
    --val crack500_448:val --max-val 40 --out $RUNS/seg_pm --checkpoint $RUNS/seg_native_e1/last.pt \
    --mode full --img-size 256 --native-crops --point-rounds 3 --point-prompts 4 --hr-head \
    --epochs 5 --batch-size 4 --lr 2e-4 --no-progress

# 4. Kernel head on the segmenter of step 3b: Huber targets from a sweep of the 15 kernels (the shipped head;
#    about 3 min on one thread). `--mode soft` trains the end-to-end mixture relaxation instead (24 min).
$PY -m crackess train kernel-head --segmenter $RUNS/seg_pm/best.pt --data crack500_448:train deepcrack:train \
    paveseg_preview:train uav_crack_kaggle:train crackforest_cfd --val crack500_448:val --out $RUNS/kh \
    --mode huber --points 4 --max-images 400 --max-val-images 40 --epochs 15 --no-progress

# 5. Package: fp16, no optimizer state, bilinear fusion upsampling (what the exported graph uses), the
#    detector's confidence threshold and sliced-detection tile (448 px: the scale of its training images at
#    its 320 px input), and the mask threshold (a logit; 1.0 was chosen by one sweep on the full validation frames,
#    which are never trained on). The shipped segmenter and head are the best box-only val epoch of step 3b.
#    The confidence threshold 0.15 and the detector epoch were chosen on nha12d_dev and paveseg_preview:val
#    together (MODEL_CARD.md): level with the previous detector on the first, most gain on the second.
$PY -m crackess weights pack --segmenter $RUNS/seg_pm/best.pt --hr-head $RUNS/seg_pm/hr_head_best.pt \
    --detector $RUNS/det_pave2/epoch_10.pt --kernel-head $RUNS/kh/kernel_head_huber.pt --conf 0.15 --tile 448 \
    --mask-threshold 1.0 --out crackess/weights
