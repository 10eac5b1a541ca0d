"""Inspecting folders of frames: one run writes masks, overlays, a JSONL manifest, a CSV and a
plot per folder, resumes after a crash, and shards across torchrun ranks.

:mod:`crackess.inspect.folder` holds the single-process run (``inspect_folder``, the output
writers); :mod:`crackess.inspect.distributed` its torchrun form. Both sit after the pipeline in
the data flow: they call it and never the other way.
"""

from .folder import inspect_folder, list_images, read_manifest, write_result

__all__ = ["inspect_folder", "list_images", "read_manifest", "write_result"]
