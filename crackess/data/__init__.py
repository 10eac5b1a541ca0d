"""crackess.data: reading images and masks, datasets, augmentations, crack boxes.

See ``docs/data.md`` for the layouts, conversion rules and the crack rule.
"""

from .boxes import gt_box_prompts, jitter_boxes, label_cracks, mask_to_boxes
from .io import MAX_PIXELS, as_bool_mask, as_rgb_uint8, read_image, read_mask, write_png_atomic
from .sample import Sample

_LAZY = {
    # these need torch; loaded on first use so the image and mask helpers work without it
    **{n: ".datasets" for n in ("CombinedDataset", "CrackDataset", "FolderPairDataset", "KhanhhaDataset",
                                 "PairDataset", "open_dataset")},
    **{n: ".augment" for n in ("ColorJitter", "Compose", "RandomFlip", "RandomRot90", "RandomScaleCrop", "Resize",
                                "default_train_augment")},
}


def __getattr__(name):
    if name in _LAZY:
        import importlib  # lazy names: importing crackess.data must not load torch

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Sample",
    "MAX_PIXELS",
    "read_image",
    "read_mask",
    "as_rgb_uint8",
    "as_bool_mask",
    "write_png_atomic",
    "PairDataset",
    "CrackDataset",
    "KhanhhaDataset",
    "FolderPairDataset",
    "CombinedDataset",
    "open_dataset",
    "Compose",
    "RandomFlip",
    "RandomRot90",
    "RandomScaleCrop",
    "Resize",
    "ColorJitter",
    "default_train_augment",
    "label_cracks",
    "mask_to_boxes",
    "gt_box_prompts",
    "jitter_boxes",
]
