"""CMRM, the Crack Mask Refinement Module: batched tensor code, its reference and the kernel head."""

from .cmrm import CMRMPointExtractor, CMRMPrompts, erode_bank, erode_ellipse, extract_prompts
from .kernel_head import KernelHead
from .reference import KERNEL_SIZES, reference_cmrm_points
from .refiner import CrackMaskRefiner, RefineOutput

__all__ = ["CMRMPointExtractor", "CMRMPrompts", "extract_prompts", "erode_ellipse", "erode_bank", "KernelHead",
           "KERNEL_SIZES", "reference_cmrm_points", "CrackMaskRefiner", "RefineOutput"]
