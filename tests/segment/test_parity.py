"""Parity with the official EdgeSAM code on the shared fixture (fp32, 1 thread).

Tolerances: 1e-4 for embeddings and low-res logits, 2e-4 for full-size
masks (two bilinear resizes), 1e-5 for IoU predictions.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crackess.segment import SamPredictor
from crackess.segment.transforms import resize_longest_side

from ..threads import single_thread
from .conftest import max_err

PROMPT_SETS = ["box1", "box2", "pts_box", "pts", "pts_mask"]


@pytest.fixture(scope="module")
def stages(edgesam, input_1024):
    with single_thread(), torch.no_grad():
        st = edgesam.image_encoder.forward_stages(input_1024)
        emb = edgesam.image_encoder(input_1024)
    return st, emb


@pytest.mark.parametrize("tap,idx", [("stage0", 0), ("stage1", 1), ("stage2", 2), ("stage3", 3)])
def test_encoder_stage_taps(stages, parity, tap, idx):
    st, _ = stages
    assert list(st[idx].shape) == parity[f"debug.{tap}.shape"].tolist()
    err = max_err(st[idx][:, :8, :16, :16], parity[f"debug.{tap}.slice"])
    mean_err = max_err(st[idx].mean((2, 3)), parity[f"debug.{tap}.channel_mean"])
    print(f"{tap}: slice {err:.2e}, channel mean {mean_err:.2e}")
    assert err <= 1e-4 * max(1.0, parity[f"debug.{tap}.slice"].abs().max().item() / 10)
    assert mean_err <= 1e-4


def test_image_embeddings_bicubic(stages, parity):
    err = max_err(stages[1], parity["image_embeddings"])
    print(f"image_embeddings (bicubic) max abs err {err:.2e}")
    assert err <= 1e-4


def test_image_embeddings_bilinear(edgesam, input_1024, parity, one_thread):
    enc = edgesam.image_encoder
    enc.upsample_mode = "bilinear"
    try:
        with torch.no_grad():
            emb = enc(input_1024)
    finally:
        enc.upsample_mode = "bicubic"
    err = max_err(emb, parity["image_embeddings_bilinear"])
    print(f"image_embeddings (bilinear) max abs err {err:.2e}")
    assert err <= 1e-4
    # The two modes really differ: a model on the wrong one would fail the bicubic test.
    assert max_err(parity["image_embeddings"], parity["image_embeddings_bilinear"]) > 0.1


def test_dense_pe(edgesam, parity):
    err = max_err(edgesam.prompt_encoder.get_dense_pe(), parity["dense_pe"])
    print(f"dense_pe max abs err {err:.2e}")
    assert err <= 1e-5


def _prompts(parity, s):
    pts = (parity[f"{s}.point_coords"], parity[f"{s}.point_labels"]) if f"{s}.point_coords" in parity else None
    return pts, parity.get(f"{s}.boxes"), parity.get(f"{s}.mask_input")


@pytest.mark.parametrize("s", PROMPT_SETS)
def test_prompt_encoder(edgesam, parity, s):
    pts, boxes, masks = _prompts(parity, s)
    with torch.no_grad():
        sparse, dense = edgesam.prompt_encoder(points=pts, boxes=boxes, masks=masks)
    e_s = max_err(sparse, parity[f"{s}.sparse_embeddings"])
    e_d = max_err(dense, parity[f"{s}.dense_embeddings"])
    print(f"{s}: sparse {e_s:.2e} dense {e_d:.2e}")
    assert e_s <= 1e-4 and e_d <= 1e-4


@pytest.mark.parametrize("s", PROMPT_SETS)
@pytest.mark.parametrize("mode,multimask", [("single", False), ("multi", True)])
def test_mask_decoder(edgesam, parity, one_thread, s, mode, multimask):
    pts, boxes, masks = _prompts(parity, s)
    with torch.no_grad():
        sparse, dense = edgesam.prompt_encoder(points=pts, boxes=boxes, masks=masks)
        low, iou = edgesam.mask_decoder(
            image_embeddings=parity["image_embeddings"], image_pe=edgesam.prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense, multimask_output=multimask,
        )
    e_m = max_err(low, parity[f"{s}.{mode}.low_res_masks"])
    e_i = max_err(iou, parity[f"{s}.{mode}.iou_predictions"])
    print(f"{s}.{mode}: low-res {e_m:.2e} iou {e_i:.2e}")
    assert e_m <= 1e-4 and e_i <= 1e-5


def test_four_output_mode_is_single_plus_multi(edgesam, parity):
    pts, boxes, _ = _prompts(parity, "box2")
    emb = parity["image_embeddings"]
    with torch.no_grad():
        all4, iou4 = edgesam.decode(emb, boxes=boxes, multimask_output=4)
    ref = torch.cat([parity["box2.single.low_res_masks"], parity["box2.multi.low_res_masks"]], dim=1)
    assert all4.shape == (2, 4, 256, 256) and iou4.shape == (2, 4)
    assert max_err(all4, ref) <= 1e-4


def test_decoder_debug_taps(edgesam, parity, one_thread):
    """Transformer outputs for box1, to localise any future mismatch."""
    dec = edgesam.mask_decoder
    taps = {}
    h1 = dec.transformer.register_forward_hook(lambda m, i, o: taps.update(q=o[0], k=o[1]))
    h2 = dec.output_upscaling.register_forward_hook(lambda m, i, o: taps.update(up=o))
    try:
        with torch.no_grad():
            edgesam.decode(parity["image_embeddings"], boxes=parity["box1.boxes"])
    finally:
        h1.remove()
        h2.remove()
    assert max_err(taps["q"], parity["box1.debug.transformer_queries_out"]) <= 1e-4
    assert max_err(taps["k"][:, :256], parity["box1.debug.transformer_keys_out.first256"]) <= 1e-4
    assert max_err(taps["up"][:, :, :32, :32], parity["box1.debug.upscaled_embedding.slice"]) <= 1e-4


# ----------------------------------------------------------------- predictor
@pytest.fixture(scope="module")
def raw_predictor(edgesam, parity):
    with single_thread():
        pred = SamPredictor(edgesam)
        pred.set_image(parity["raw.image"].numpy())
    return pred


def test_resize_matches_pil_exactly(parity):
    out = resize_longest_side(parity["raw.image"].numpy())
    assert out.dtype == np.uint8
    assert np.array_equal(out, parity["raw.resized"].numpy())


def test_predictor_sizes_and_embedding(raw_predictor, parity):
    assert raw_predictor.original_size == tuple(parity["raw.original_size"].tolist())
    assert raw_predictor.input_size == tuple(parity["raw.input_size"].tolist())
    err = max_err(raw_predictor.features, parity["raw.image_embeddings"])
    print(f"raw image embeddings max abs err {err:.2e}")
    assert err <= 1e-4


@pytest.mark.parametrize("mode,multimask", [("single", False), ("multi", True)])
def test_predictor_box_full_resolution(raw_predictor, parity, one_thread, mode, multimask):
    masks, iou, low = raw_predictor.predict(box=parity["raw.box_orig"].numpy(), multimask_output=multimask,
                                            return_logits=True)
    e_full = max_err(masks, parity[f"raw.box.{mode}.masks"])
    e_low = max_err(low, parity[f"raw.box.{mode}.low_res_masks"])
    e_iou = max_err(iou, parity[f"raw.box.{mode}.iou_predictions"])
    print(f"raw box {mode}: full-res {e_full:.2e} low-res {e_low:.2e} iou {e_iou:.2e}")
    assert masks.shape == tuple(parity[f"raw.box.{mode}.masks"].shape)
    assert e_full <= 2e-4 and e_low <= 1e-4 and e_iou <= 1e-5


def test_predictor_points_full_resolution(raw_predictor, parity, one_thread):
    masks, iou, low = raw_predictor.predict(
        point_coords=parity["raw.points.point_coords"].numpy(), point_labels=parity["raw.points.point_labels"].numpy(),
        multimask_output=False, return_logits=True,
    )
    e_full = max_err(masks, parity["raw.points.single.masks"])
    e_iou = max_err(iou, parity["raw.points.single.iou_predictions"])
    print(f"raw points: full-res {e_full:.2e} iou {e_iou:.2e}")
    assert e_full <= 2e-4 and e_iou <= 1e-5
    assert max_err(low, parity["raw.points.single.low_res_masks"]) <= 1e-4


def test_predictor_bool_masks_are_thresholded_logits(raw_predictor, parity):
    box = parity["raw.box_orig"].numpy()
    logits, _, _ = raw_predictor.predict(box=box, multimask_output=False, return_logits=True)
    masks, _, _ = raw_predictor.predict(box=box, multimask_output=False)
    assert masks.dtype == bool
    assert np.array_equal(masks, logits > 0.0)


def test_fused_encoder_matches_unfused(edgesam_ckpt, input_1024, parity, one_thread):
    from crackess.segment import EdgeSAM

    fused = EdgeSAM.from_checkpoint(edgesam_ckpt, fuse=True)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in fused.image_encoder.modules())
    assert n_bn == 0
    with torch.no_grad():
        emb = fused.image_encoder(input_1024)
    err = max_err(emb, parity["image_embeddings"])
    print(f"fused encoder max abs err {err:.2e}")
    assert err <= 1e-4
