"""DiceFocalLoss (paper Eq. 2-5) against values worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from crackess.errors import InputError
from crackess.train.losses import DiceFocalLoss, dice_focal_loss, dice_loss, focal_loss

LN4, LN9 = math.log(4.0), math.log(9.0)


def _sample_a():
    # sigmoid(logits) = [0.8, 0.2, 0.5, 0.9], targets [1, 0, 1, 0]
    logits = torch.tensor([[LN4, -LN4, 0.0, LN9]], dtype=torch.float64)
    target = torch.tensor([[1.0, 0.0, 1.0, 0.0]], dtype=torch.float64)
    return logits, target


# Hand computation for sample A, gamma = 4:
#   pixel 1: y=1, p_t=0.8: 0.2^4 * -ln 0.8 = 0.0016 * 0.22314355 = 0.00035703
#   pixel 2: y=0, p_t=0.8: same                                   = 0.00035703
#   pixel 3: y=1, p_t=0.5: 0.5^4 * ln 2    = 0.0625 * 0.69314718 = 0.04332170
#   pixel 4: y=0, p_t=0.1: 0.9^4 * ln 10   = 0.6561 * 2.30258509 = 1.51072608
#   FL = (0.00035703 + 0.00035703 + 0.04332170 + 1.51072608) / 4 = 0.38869046
#   Dice: sum p g = 0.8 + 0.5 = 1.3; sum p^2 = 0.64 + 0.04 + 0.25 + 0.81 = 1.74; sum g^2 = 2
#   DL = 1 - 2.6 / 3.74 = 0.30481283
#   L  = 0.8 * 0.30481283 + 0.2 * 0.38869046 = 0.32158836
FL_A, DL_A, L_A = 0.38869046, 0.30481283, 0.32158836
# Sample B: logits 0 (p = 0.5) everywhere, empty target.
#   FL = 0.0625 * ln 2 = 0.04332170; DL = 1 - 0 / (1 + 0) = 1; L = 0.8 + 0.2 * 0.04332170 = 0.80866434
FL_B, DL_B, L_B = 0.04332170, 1.0, 0.80866434


def test_hand_values_single_sample():
    x, g = _sample_a()
    assert focal_loss(x, g, gamma=4.0).item() == pytest.approx(FL_A, abs=1e-7)
    assert dice_loss(x, g, smooth=0.0).item() == pytest.approx(DL_A, abs=1e-7)
    assert dice_focal_loss(x, g, smooth=0.0).item() == pytest.approx(L_A, abs=1e-7)
    # The default smooth (1e-5) moves the value by less than 1e-5.
    assert dice_focal_loss(x, g).item() == pytest.approx(L_A, abs=1e-5)


def test_hand_values_batch_and_reductions():
    xa, ga = _sample_a()
    x = torch.cat([xa, torch.zeros(1, 4, dtype=torch.float64)])
    g = torch.cat([ga, torch.zeros(1, 4, dtype=torch.float64)])
    per = dice_focal_loss(x, g, smooth=0.0, reduction="none")
    assert per.shape == (2,)
    assert per.tolist() == pytest.approx([L_A, L_B], abs=1e-7)
    assert dice_focal_loss(x, g, smooth=0.0).item() == pytest.approx((L_A + L_B) / 2, abs=1e-7)
    assert dice_focal_loss(x, g, smooth=0.0, reduction="sum").item() == pytest.approx(L_A + L_B, abs=1e-7)
    # Batch Dice pools the sums: 1 - 2 * 1.3 / (3.74 + 1) = 0.45147679; focal mean (FL_A + FL_B) / 2 = 0.21600608
    want = 0.8 * 0.45147679 + 0.2 * 0.21600608
    assert dice_focal_loss(x, g, smooth=0.0, batch_dice=True).item() == pytest.approx(want, abs=1e-7)


def test_module_defaults_are_the_papers():
    m = DiceFocalLoss()
    assert (m.lambda_dice, m.lambda_focal, m.gamma) == (0.8, 0.2, 4.0)
    x, g = _sample_a()
    assert m(x.view(1, 1, 2, 2), g.view(1, 1, 2, 2)).item() == pytest.approx(L_A, abs=1e-5)
    assert "gamma=4.0" in repr(m)


def test_bool_target_and_image_shapes():
    x, g = _sample_a()
    a = dice_focal_loss(x.view(1, 1, 2, 2), g.view(1, 1, 2, 2).bool(), smooth=0.0)
    assert a.item() == pytest.approx(L_A, abs=1e-7)


def test_gamma_zero_is_bce_and_soft_targets():
    torch.manual_seed(0)
    x = torch.randn(3, 1, 5, 5, dtype=torch.float64) * 3
    g = (torch.rand(3, 1, 5, 5, dtype=torch.float64) > 0.5).double()
    bce = F.binary_cross_entropy_with_logits(x, g)
    assert focal_loss(x, g, gamma=0.0).item() == pytest.approx(bce.item(), rel=1e-12)
    soft = torch.rand(3, 1, 5, 5, dtype=torch.float64)
    bce_soft = F.binary_cross_entropy_with_logits(x, soft)
    assert focal_loss(x, soft, gamma=0.0).item() == pytest.approx(bce_soft.item(), rel=1e-12)
    # soft rule: (1 - p_t)^gamma with p_t = g p + (1 - g)(1 - p)
    p = torch.sigmoid(x)
    pt = soft * p + (1 - soft) * (1 - p)
    ce = -(soft * torch.log(p) + (1 - soft) * torch.log(1 - p))
    assert focal_loss(x, soft, gamma=2.0).item() == pytest.approx(((1 - pt) ** 2 * ce).mean().item(), rel=1e-10)


def test_extreme_logits_stay_finite():
    # Naive log(1 - sigmoid(30)) is log(0) in float32; the loss must be ~30.
    x = torch.tensor([[30.0]])
    assert focal_loss(x, torch.tensor([[0.0]])).item() == pytest.approx(30.0, rel=1e-5)
    x = torch.tensor([[1e4, -1e4, 80.0, -80.0]], requires_grad=True)
    g = torch.tensor([[0.0, 1.0, 1.0, 0.0]])
    loss = dice_focal_loss(x, g)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(x.grad).all()
    # Empty target and a confidently empty prediction: defined (0), not 0/0.
    z = dice_focal_loss(torch.full((1, 16), -100.0), torch.zeros(1, 16))
    assert torch.isfinite(z) and z.item() == pytest.approx(0.0, abs=1e-6)


def test_half_precision_input_computes_in_float32():
    x, g = _sample_a()
    out = dice_focal_loss(x.half(), g.half(), smooth=0.0)
    assert out.dtype == torch.float32
    assert out.item() == pytest.approx(L_A, abs=2e-3)


@pytest.mark.parametrize("batch_dice", [False, True])
def test_gradcheck_float64(batch_dice, one_thread):
    torch.manual_seed(1)
    x = (torch.randn(2, 1, 4, 4, dtype=torch.float64) * 2).requires_grad_()
    g = (torch.rand(2, 1, 4, 4, dtype=torch.float64) > 0.6).double()
    assert torch.autograd.gradcheck(lambda t: dice_focal_loss(t, g, batch_dice=batch_dice), (x,))
    soft = torch.rand(2, 1, 4, 4, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: dice_focal_loss(t, soft, gamma=1.5), (x,))


def test_loss_falls_when_logits_move_toward_target(one_thread):
    g = torch.zeros(1, 1, 8, 8)
    g[..., 3:5, :] = 1
    x = torch.zeros(1, 1, 8, 8, requires_grad=True)
    opt = torch.optim.Adam([x], lr=0.3)
    first = None
    for _ in range(30):
        opt.zero_grad()
        loss = DiceFocalLoss()(x, g)
        first = first if first is not None else loss.item()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first


def test_bad_input():
    x, g = _sample_a()
    with pytest.raises(InputError, match="differs from logits shape"):
        dice_focal_loss(x, g[:, :3])
    with pytest.raises(InputError, match="floating point"):
        dice_focal_loss(x.long(), g)
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        dice_focal_loss(x, g * 255)
    with pytest.raises(InputError, match="at least 2 dims"):
        dice_focal_loss(x[0], g[0])
    with pytest.raises(InputError, match="tensors"):
        dice_focal_loss(x.numpy(), g)
    with pytest.raises(InputError, match="reduction"):
        dice_focal_loss(x, g, reduction="avg")
    with pytest.raises(InputError, match="batch_dice"):
        dice_focal_loss(x, g, batch_dice=True, reduction="none")
    with pytest.raises(InputError, match="gamma"):
        DiceFocalLoss(gamma=-1.0)
    with pytest.raises(InputError, match="lambda_dice"):
        DiceFocalLoss(lambda_dice=float("nan"))
    with pytest.raises(InputError, match="empty"):
        dice_focal_loss(torch.zeros(0, 4), torch.zeros(0, 4))


def test_weights_leave_pixels_out_of_both_terms():
    torch.manual_seed(0)
    logits = torch.randn(2, 1, 6, 6, dtype=torch.float64)
    target = (torch.rand(2, 1, 6, 6) > 0.6).double()
    w = torch.ones_like(target)
    assert torch.allclose(dice_focal_loss(logits, target, weight=w), dice_focal_loss(logits, target))
    w[:, :, :, 3:] = 0
    left = dice_focal_loss(logits[..., :3].contiguous(), target[..., :3].contiguous(), reduction="none")
    assert torch.allclose(dice_focal_loss(logits, target, weight=w, reduction="none"), left)
    # what the ignored pixels hold changes nothing
    noisy = target.clone()
    noisy[..., 3:] = 1 - noisy[..., 3:]
    assert torch.allclose(DiceFocalLoss()(logits, noisy, w), DiceFocalLoss()(logits, target, w))
    with pytest.raises(InputError, match="weight"):
        dice_focal_loss(logits, target, weight=w[..., :2])
