"""The end-to-end chain: :class:`Pipeline` and its :class:`CrackResult`."""

from .pipeline import Pipeline
from .result import Crack, CrackResult

__all__ = ["Pipeline", "CrackResult", "Crack"]
