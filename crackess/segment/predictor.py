"""Embed an image once, prompt it many times (segment-anything's predictor API)."""

from __future__ import annotations

import numpy as np
import torch

from .._checks import check_boxes, check_points, check_rgb_image
from ..errors import ImageError, InputError, PromptError
from .edge_sam import EdgeSAM
from .transforms import apply_boxes, apply_coords, model_input_hw, postprocess_masks, resize_longest_side


class SamPredictor:
    """Predictor around an :class:`EdgeSAM` model.

    ``set_image`` runs the encoder once; ``predict`` and ``predict_batch``
    then run only the prompt encoder and mask decoder. Prompts are numpy
    arrays in original-image pixels; masks come back at the original size.
    """

    def __init__(self, model: EdgeSAM):
        if not isinstance(model, EdgeSAM):
            raise InputError(f"SamPredictor needs an EdgeSAM model, got {type(model).__name__}")
        self.model = model
        self.reset_image()

    # ------------------------------------------------------------------ image
    def reset_image(self) -> None:
        self.features: torch.Tensor | None = None
        self.original_size: tuple[int, int] | None = None
        self.input_size: tuple[int, int] | None = None
        self.is_image_set = False

    @torch.no_grad()
    def set_image(self, image: np.ndarray, image_format: str = "RGB") -> None:
        """Embed an ``HxWx3`` uint8 image (RGB, or BGR with ``image_format="BGR"``)."""
        if image_format not in ("RGB", "BGR"):
            raise ImageError(f"image_format must be 'RGB' or 'BGR', got {image_format!r}")
        image = check_rgb_image(image)
        if image_format == "BGR":
            image = np.ascontiguousarray(image[..., ::-1])
        resized = resize_longest_side(image, self.model.img_size)
        x = torch.from_numpy(np.array(resized, copy=True)).to(self.model.device).permute(2, 0, 1).unsqueeze(0).float()
        self.set_torch_image(x, image.shape[:2])

    @torch.no_grad()
    def set_torch_image(self, transformed_image: torch.Tensor, original_image_size: tuple[int, int]) -> None:
        """Embed a ``(1, 3, h, w)`` RGB 0..255 tensor already resized so that max(h, w) = 1024."""
        if not isinstance(transformed_image, torch.Tensor) or transformed_image.dim() != 4 or \
                transformed_image.shape[:2] != (1, 3):
            shape = tuple(getattr(transformed_image, "shape", ()))
            raise ImageError(f"transformed_image must be a (1, 3, h, w) tensor, got shape {shape}")
        if max(transformed_image.shape[-2:]) != self.model.img_size:
            raise ImageError(f"transformed_image's longest side must be {self.model.img_size}, got "
                             f"{tuple(transformed_image.shape[-2:])}")
        self.reset_image()
        self.original_size = (int(original_image_size[0]), int(original_image_size[1]))
        self.input_size = (int(transformed_image.shape[-2]), int(transformed_image.shape[-1]))
        x = self.model.preprocess(transformed_image.to(self.model.device))
        self.features = self.model.image_encoder(x)
        self.is_image_set = True

    def get_image_embedding(self) -> torch.Tensor:
        """``(1, 256, 64, 64)`` embedding of the current image."""
        features, _, _ = self._need_image()
        return features

    def _need_image(self) -> tuple[torch.Tensor, tuple[int, int], tuple[int, int]]:
        """``(features, original_size, input_size)`` of the current image, or :class:`InputError`."""
        if not self.is_image_set or self.features is None or self.original_size is None or self.input_size is None:
            raise InputError("no image set: call set_image(image) before predicting")
        return self.features, self.original_size, self.input_size

    # ------------------------------------------------------------------ prompts
    def predict(self, point_coords: np.ndarray | None = None, point_labels: np.ndarray | None = None,
                box: np.ndarray | None = None, mask_input: np.ndarray | None = None, multimask_output: bool = True,
                return_logits: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One prompt set (points and/or one box, optionally a low-res mask).

        Args:
            point_coords: ``(N, 2)`` ``(x, y)`` in original pixels.
            point_labels: ``(N,)`` 1 positive, 0 negative, -1 padding.
            box: ``(4,)`` XYXY in original pixels; clipped to the image.
            mask_input: ``(1, 256, 256)`` low-res logits from an earlier call.
            multimask_output: three candidate masks (True) or one (False).
            return_logits: return logits instead of bool masks.

        Returns:
            ``(masks (C, H, W), iou (C,), low_res (C, 256, 256))``.
        """
        _, original_size, _ = self._need_image()
        if point_coords is None and point_labels is None and box is None and mask_input is None:
            raise PromptError("no prompt given: pass point_coords/point_labels, box or mask_input")
        coords_t, labels_t, box_t, mask_t = None, None, None, None
        if point_coords is not None or point_labels is not None:
            c, lab = check_points(point_coords, point_labels, original_size)
            if c.ndim != 2:
                raise PromptError(f"point_coords must have shape (N, 2) for predict, got {c.shape}; "
                                  "use predict_batch for several prompt sets")
            coords_t = self._t(apply_coords(c, original_size, self.model.img_size))[None]
            labels_t = torch.as_tensor(lab, device=self.model.device)[None]
        if box is not None:
            b = check_boxes(box, original_size, name="box")
            if b.shape[0] != 1:
                raise PromptError(f"predict takes one box, got {b.shape[0]}; use predict_batch for several")
            box_t = self._t(apply_boxes(b, original_size, self.model.img_size))
        if mask_input is not None:
            mask_t = self._mask_tensor(mask_input, 1)
        masks, iou, low = self.predict_torch(coords_t, labels_t, box_t, mask_t, multimask_output, return_logits)
        return masks[0].cpu().numpy(), iou[0].cpu().numpy(), low[0].cpu().numpy()

    def predict_batch(self, boxes: np.ndarray | None = None, point_coords: np.ndarray | None = None,
                      point_labels: np.ndarray | None = None, multimask_output: bool = False,
                      return_logits: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """K prompt sets in **one** decoder call, one result per set.

        Args:
            boxes: ``(K, 4)`` XYXY in original pixels, clipped to the image.
            point_coords: ``(K, N, 2)`` points per set (pad with label -1).
            point_labels: ``(K, N)``.

        Returns:
            ``(masks (K, C, H, W), iou (K, C), low_res (K, C, 256, 256))``.
        """
        _, original_size, _ = self._need_image()
        if boxes is None and point_coords is None and point_labels is None:
            raise PromptError("no prompt given: pass boxes and/or point_coords with point_labels")
        k = None
        box_t = coords_t = labels_t = None
        if boxes is not None:
            b = check_boxes(boxes, original_size)
            k = b.shape[0]
            box_t = self._t(apply_boxes(b, original_size, self.model.img_size))
        if point_coords is not None or point_labels is not None:
            c, lab = check_points(point_coords, point_labels, original_size)
            if c.ndim == 2:
                c, lab = c[None], lab[None]
            if c.ndim != 3:
                raise PromptError(f"point_coords must have shape (K, N, 2), got {c.shape}")
            if k is not None and c.shape[0] != k:
                raise PromptError(f"{k} boxes but {c.shape[0]} point sets: give one point set per box")
            coords_t = self._t(apply_coords(c, original_size, self.model.img_size))
            labels_t = torch.as_tensor(lab, device=self.model.device)
        masks, iou, low = self.predict_torch(coords_t, labels_t, box_t, None, multimask_output, return_logits)
        return masks.cpu().numpy(), iou.cpu().numpy(), low.cpu().numpy()

    @torch.no_grad()
    def predict_torch(self, point_coords: torch.Tensor | None, point_labels: torch.Tensor | None,
                      boxes: torch.Tensor | None = None, mask_input: torch.Tensor | None = None,
                      multimask_output: bool = True, return_logits: bool = False):
        """Batched prompts already in the **model frame**, as tensors.

        ``point_coords (B, N, 2)``, ``point_labels (B, N)``, ``boxes (B, 4)``,
        ``mask_input (B, 1, 256, 256)``. Returns masks ``(B, C, H, W)`` in the
        original frame, iou ``(B, C)`` and low-res logits ``(B, C, 256, 256)``.
        """
        features, original_size, input_size = self._need_image()
        points: tuple[torch.Tensor, torch.Tensor] | None = None
        if point_coords is not None:
            if point_labels is None:
                raise PromptError("point_coords and point_labels must be given together")
            points = (point_coords, point_labels)
        low, iou = self.model.decode(features, points=points, boxes=boxes, mask_input=mask_input,
                                     multimask_output=multimask_output)
        masks = postprocess_masks(low, input_size, original_size, self.model.img_size)
        if not return_logits:
            masks = masks > self.model.mask_threshold
        return masks, iou, low

    # ------------------------------------------------------------------ helpers
    def _t(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=torch.float32, device=self.model.device)

    def _mask_tensor(self, mask_input, k: int) -> torch.Tensor:
        m = np.asarray(mask_input, dtype=np.float32)
        if m.ndim == 2:
            m = m[None]
        if m.shape != (1, 256, 256):
            raise PromptError(f"mask_input must have shape (1, 256, 256) low-res logits, got {m.shape}")
        if not np.isfinite(m).all():
            raise PromptError("mask_input contains NaN or Inf")
        return self._t(m)[None].expand(k, -1, -1, -1)

    @staticmethod
    def preprocess_shape(h: int, w: int, long_side: int = 1024) -> tuple[int, int]:
        """The image's size after :meth:`set_image`'s resize (each side at least one pixel)."""
        return model_input_hw(h, w, long_side)


__all__ = ["SamPredictor"]
