"""The state-dict layout is the official one: same keys, shapes and order."""

from __future__ import annotations

from crackess.segment import EdgeSAM


def _ref_keys(edgesam_dir):
    rows = []
    for line in (edgesam_dir / "keys.txt").read_text().splitlines():
        name, shape, dtype = line.split()
        dims = shape.strip("[]")
        rows.append((name, tuple(int(d) for d in dims.split(",")) if dims else (), dtype))
    return rows


def test_keys_shapes_and_order_match_keys_txt(edgesam_dir):
    ref = _ref_keys(edgesam_dir)
    sd = EdgeSAM().state_dict()
    assert len(sd) == len(ref) == 821
    assert list(sd) == [r[0] for r in ref]
    for name, shape, dtype in ref:
        assert tuple(sd[name].shape) == shape, name
        assert str(sd[name].dtype).replace("torch.", "") == dtype, name


def test_parameter_counts_match_the_released_model():
    m = EdgeSAM()
    count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    assert count(m.image_encoder) == 5_517_552
    assert count(m.prompt_encoder) == 6_220
    assert count(m.mask_decoder) == 4_058_340
    assert count(m) == 9_582_112


def test_pixel_constants_are_not_in_the_state_dict():
    sd = EdgeSAM().state_dict()
    assert "pixel_mean" not in sd and "pixel_std" not in sd
    assert "prompt_encoder.pe_layer.positional_encoding_gaussian_matrix" in sd
