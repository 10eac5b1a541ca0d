"""Box fusion: one box per crack out of the overlapping boxes of neighbouring slices."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
import torch

from crackess.detect.box_ops import fuse_contained


def _rows(boxes, scores, valid):
    return [(tuple(b.tolist()), round(float(s), 4)) for b, s, v in zip(boxes, scores, valid) if v]


def _greedy(boxes: np.ndarray, scores: np.ndarray, thr: float) -> list:
    """The rule written as a plain loop: each box joins the first earlier box it overlaps, groups
    are the trees of those links, a group becomes its union box with its best score."""
    n = len(boxes)
    parent = list(range(n))
    for j in range(n):
        for i in range(j):
            x0, y0 = max(boxes[i, 0], boxes[j, 0]), max(boxes[i, 1], boxes[j, 1])
            x1, y1 = min(boxes[i, 2], boxes[j, 2]), min(boxes[i, 3], boxes[j, 3])
            inter = max(x1 - x0, 0) * max(y1 - y0, 0)
            small = min(np.prod(boxes[i, 2:] - boxes[i, :2]), np.prod(boxes[j, 2:] - boxes[j, :2]))
            if inter / max(small, 1e-9) > thr:
                parent[j] = i
                break

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k
    groups: dict[int, list[int]] = {}
    for k in range(n):
        groups.setdefault(root(k), []).append(k)
    out = []
    for r in sorted(groups):
        m = boxes[groups[r]]
        out.append(((float(m[:, 0].min()), float(m[:, 1].min()), float(m[:, 2].max()), float(m[:, 3].max())),
                    round(float(scores[r]), 4)))
    return out


def test_contained_boxes_join_and_partial_overlaps_stay():
    b = torch.tensor([[0, 0, 100, 100], [80, 10, 120, 40], [90, 0, 100, 10], [300, 300, 310, 310],
                      [0, 0, 0, 0]], dtype=torch.float32)
    s = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.0])
    v = torch.tensor([True, True, True, True, False])
    fb, fs, fv = fuse_contained(b, s, v)
    assert fb.shape == b.shape and fs.shape == s.shape and fv.shape == v.shape
    assert fv.tolist() == [True, True, True, False, False]       # valid rows first
    assert _rows(fb, fs, fv) == [((0, 0, 100, 100), 0.9), ((80, 10, 120, 40), 0.8), ((300, 300, 310, 310), 0.6)]
    assert (fb[~fv] == 0).all() and (fs[~fv] == 0).all()


def test_a_crack_cut_by_a_slice_border_becomes_one_union_box():
    # the whole crack seen by one slice, its end seen again (cut) by the next
    b = torch.tensor([[100, 100, 400, 160], [320, 120, 440, 150]], dtype=torch.float32)
    fb, fs, fv = fuse_contained(b, torch.tensor([0.9, 0.8]), torch.tensor([True, True]))
    # two thirds of the cut box lie in the whole one: their IoU is only 0.19, so NMS kept both
    assert _rows(fb, fs, fv) == [((100, 100, 440, 160), 0.9)]


@pytest.mark.parametrize("seed", range(8))
def test_tensor_fusion_equals_the_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n = 24
    xy = rng.uniform(0, 400, (n, 2))
    wh = rng.uniform(5, 120, (n, 2))
    boxes = np.concatenate([xy, xy + wh], 1).astype(np.float32)
    scores = np.sort(rng.uniform(0.1, 1.0, n))[::-1].astype(np.float32)
    k_valid = int(rng.integers(0, n + 1))
    valid = np.arange(n) < k_valid
    fb, fs, fv = fuse_contained(torch.from_numpy(boxes), torch.from_numpy(scores.copy()), torch.from_numpy(valid))
    got = sorted(_rows(fb, fs, fv), key=lambda r: -r[1])
    want = sorted(_greedy(boxes[:k_valid], scores[:k_valid], 0.5), key=lambda r: -r[1])
    assert [r[1] for r in got] == [r[1] for r in want]
    assert np.allclose([r[0] for r in got], [r[0] for r in want]) if want else not got
    assert list(fs[fv]) == sorted(fs[fv].tolist(), reverse=True)


def test_empty_and_all_invalid_inputs():
    e = fuse_contained(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.bool))
    assert e[0].shape == (0, 4)
    b = torch.rand(5, 4)
    fb, fs, fv = fuse_contained(b, torch.zeros(5), torch.zeros(5, dtype=torch.bool))
    assert not fv.any() and (fb == 0).all()


class _Fuse(torch.nn.Module):
    def forward(self, boxes, scores, valid):
        return fuse_contained(boxes, scores, valid)


def test_fusion_exports_to_onnx_and_runs_the_same(tmp_path):
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 300, (16, 2))
    boxes = torch.from_numpy(np.concatenate([xy, xy + rng.uniform(5, 90, (16, 2))], 1).astype(np.float32))
    scores = torch.from_numpy(np.sort(rng.uniform(0.1, 1, 16))[::-1].copy().astype(np.float32))
    valid = torch.arange(16) < 12
    path = tmp_path / "fuse.onnx"
    torch.onnx.export(_Fuse(), (boxes, scores, valid), str(path), opset_version=17, dynamo=False,
                      input_names=["boxes", "scores", "valid"], output_names=["b", "s", "v"])
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ob, os_, ov = sess.run(None, {"boxes": boxes.numpy(), "scores": scores.numpy(), "valid": valid.numpy()})
    tb, ts, tv = fuse_contained(boxes, scores, valid)
    assert np.array_equal(ov, tv.numpy()) and np.allclose(ob, tb.numpy()) and np.allclose(os_, ts.numpy())
