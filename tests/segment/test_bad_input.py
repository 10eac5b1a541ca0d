"""Bad input gets a typed crackess error that names the problem."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch

import crackess
from crackess.segment import EdgeSAM, SamPredictor


@pytest.fixture(scope="module")
def pred(edgesam):
    p = SamPredictor(edgesam)
    p.set_image(np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8))
    return p


@pytest.mark.parametrize("shape", [(120, 160), (120, 160, 1), (120, 160, 4), (3, 120, 160), (120, 160, 2)])
def test_wrong_channel_count(edgesam, shape):
    with pytest.raises(crackess.ImageError, match="HxWx3"):
        SamPredictor(edgesam).set_image(np.zeros(shape, np.uint8))


@pytest.mark.parametrize("shape", [(0, 10, 3), (10, 0, 3)])
def test_empty_image(edgesam, shape):
    with pytest.raises(crackess.ImageError, match="empty"):
        SamPredictor(edgesam).set_image(np.zeros(shape, np.uint8))


def test_float_image_out_of_range(edgesam):
    with pytest.raises(crackess.ImageError, match=r"\[0, 255\]"):
        SamPredictor(edgesam).set_image(np.full((8, 8, 3), 300.0, np.float32))
    with pytest.raises(crackess.ImageError, match="0..1"):
        SamPredictor(edgesam).set_image(np.full((8, 8, 3), 0.5, np.float32))
    with pytest.raises(crackess.ImageError, match="NaN"):
        SamPredictor(edgesam).set_image(np.full((8, 8, 3), np.nan, np.float32))


def test_unsupported_dtypes_and_types(edgesam):
    with pytest.raises(crackess.ImageError, match="uint16"):
        SamPredictor(edgesam).set_image(np.zeros((8, 8, 3), np.uint16))
    with pytest.raises(crackess.ImageError, match="torch tensor"):
        SamPredictor(edgesam).set_image(torch.zeros(8, 8, 3, dtype=torch.uint8))
    with pytest.raises(crackess.ImageError, match="numpy array"):
        SamPredictor(edgesam).set_image([[1, 2, 3]])
    with pytest.raises(crackess.ImageError, match="image_format"):
        SamPredictor(edgesam).set_image(np.zeros((8, 8, 3), np.uint8), image_format="HSV")


def test_bad_input_errors_are_also_value_errors(edgesam):
    with pytest.raises(ValueError):
        SamPredictor(edgesam).set_image(np.zeros((8, 8), np.uint8))


def test_predict_before_set_image(edgesam):
    with pytest.raises(crackess.InputError, match="set_image"):
        SamPredictor(edgesam).predict(box=np.array([0, 0, 5, 5]))


def test_empty_prompts(pred):
    with pytest.raises(crackess.PromptError, match="no prompt"):
        pred.predict()
    with pytest.raises(crackess.PromptError, match="no prompt"):
        pred.predict_batch()
    with pytest.raises(crackess.PromptError, match="empty"):
        pred.predict_batch(boxes=np.zeros((0, 4)))
    with pytest.raises(crackess.PromptError, match="empty"):
        pred.predict(point_coords=np.zeros((0, 2)), point_labels=np.zeros((0,)))


def test_boxes_outside_the_image_are_clipped(pred):
    inside = np.array([0, 0, 160, 120], dtype=np.float64)
    beyond = np.array([-50, -20, 400, 300], dtype=np.float64)
    a = pred.predict(box=inside, multimask_output=False, return_logits=True)[0]
    b = pred.predict(box=beyond, multimask_output=False, return_logits=True)[0]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("box,msg", [
    ([200, 200, 300, 300], "outside"),
    ([50, 50, 10, 10], "x2 < x1"),
    ([np.nan, 0, 10, 10], "NaN"),
    ([0, 0, 10], r"\(K, 4\)"),
    ("abcd", "numeric"),
])
def test_bad_boxes(pred, box, msg):
    with pytest.raises(crackess.PromptError, match=msg):
        pred.predict_batch(boxes=np.asarray(box) if not isinstance(box, str) else box)


def test_bad_points(pred):
    with pytest.raises(crackess.PromptError, match="point_labels must be 1"):
        pred.predict(point_coords=np.array([[10, 10]]), point_labels=np.array([2]))
    with pytest.raises(crackess.PromptError, match="does not match"):
        pred.predict(point_coords=np.array([[10, 10], [20, 20]]), point_labels=np.array([1]))
    with pytest.raises(crackess.PromptError, match="together"):
        pred.predict(point_coords=np.array([[10, 10]]))
    with pytest.raises(crackess.PromptError, match="outside"):
        pred.predict(point_coords=np.array([[1000, 10]]), point_labels=np.array([1]))
    with pytest.raises(crackess.PromptError, match="one point set per box"):
        pred.predict_batch(boxes=np.array([[0, 0, 10, 10]] * 2), point_coords=np.zeros((3, 1, 2)),
                           point_labels=np.ones((3, 1)))


def test_bad_mask_input(pred):
    with pytest.raises(crackess.PromptError, match="256, 256"):
        pred.predict(box=np.array([0, 0, 10, 10]), mask_input=np.zeros((64, 64)))


def test_bad_multimask_value(edgesam, parity):
    with pytest.raises(ValueError, match="multimask_output"):
        edgesam.decode(parity["image_embeddings"], boxes=parity["box1.boxes"], multimask_output=2)


# ----------------------------------------------------------------- checkpoints
def test_checkpoint_of_another_model(tmp_path, fixtures_dir):
    with pytest.raises(crackess.CheckpointMismatchError) as ei:
        EdgeSAM.from_checkpoint(fixtures_dir / "yolov8" / "yolov8n_random_state.pt")
    err = ei.value
    assert err.missing and err.unexpected
    assert "missing key" in str(err) and "unexpected key" in str(err) and "model.0.conv.weight" in str(err)


def test_checkpoint_with_a_wrong_shape(tmp_path, edgesam):
    sd = {k: v.clone() for k, v in edgesam.state_dict().items()}
    sd["mask_decoder.iou_token.weight"] = torch.zeros(1, 128)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(crackess.CheckpointMismatchError, match="iou_token.weight") as ei:
        EdgeSAM.from_checkpoint(tmp_path / "bad.pt")
    assert ei.value.shape_mismatch[0][0] == "mask_decoder.iou_token.weight"


def test_missing_empty_corrupt_and_dir_checkpoints(tmp_path, edgesam_ckpt):
    with pytest.raises(crackess.CheckpointError, match="not found"):
        EdgeSAM.from_checkpoint(tmp_path / "nope.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(crackess.CheckpointError, match="empty"):
        EdgeSAM.from_checkpoint(tmp_path / "empty.pth")
    (tmp_path / "text.pth").write_text("not a checkpoint")
    with pytest.raises(crackess.CheckpointError):
        EdgeSAM.from_checkpoint(tmp_path / "text.pth")
    data = edgesam_ckpt.read_bytes()
    (tmp_path / "trunc.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(crackess.CheckpointError, match="corrupt"):
        EdgeSAM.from_checkpoint(tmp_path / "trunc.pth")
    with pytest.raises(crackess.CheckpointError, match="directory"):
        EdgeSAM.from_checkpoint(tmp_path)


class _Payload:
    def __reduce__(self):
        return (print, ("CRACKESS_TEST_MARKER_SHOULD_NOT_PRINT",))


def test_pickled_code_is_refused_and_not_run(tmp_path, capfd):
    torch.save({"model": {"w": torch.zeros(1)}, "x": _Payload()}, tmp_path / "evil.pth")
    with pytest.raises(crackess.UnsafeCheckpointError) as ei:
        EdgeSAM.from_checkpoint(tmp_path / "evil.pth")
    assert "print" in str(ei.value) and "print" in (ei.value.global_name or "")
    assert "CRACKESS_TEST_MARKER" not in capfd.readouterr().out


def test_a_name_only_pickle_is_refused(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x02cposix\nsystem\n.")
        z.writestr("archive/version", "3\n")
    (tmp_path / "name.pth").write_bytes(buf.getvalue())
    with pytest.raises(crackess.CheckpointError):
        EdgeSAM.from_checkpoint(tmp_path / "name.pth")


@pytest.mark.parametrize("payload", [b"\x80\x02.", b"\x80\x02]q\x00.", b"garbage" * 10, b"PK\x03\x04" + b"\x00" * 40])
def test_garbage_files_give_checkpoint_errors(tmp_path, payload):
    (tmp_path / "g.pt").write_bytes(payload)
    with pytest.raises(crackess.CheckpointError):
        EdgeSAM.from_checkpoint(tmp_path / "g.pt")
