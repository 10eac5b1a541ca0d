"""Crack datasets: the shared layout, the Khanhha layout and plain folder pairs.

Layouts
-------
``CrackDataset`` (the layout of ``../shared/data``)::

    <set>/images/<stem>.jpg      RGB image
    <set>/masks/<stem>.png       mask, 0 = background, 255 = crack
    <set>/splits/<split>.txt     one stem per line (optional)
    <set>/classes/<stem>.png     class map (optional): pixels of the codes in
                                 ``IGNORE_CLASSES`` become ``Sample.ignore``

``KhanhhaDataset`` (Khanhha's crack_segmentation_dataset)::

    <root>/train/images/<stem>.jpg   <root>/train/masks/<stem>.jpg
    <root>/test/images/<stem>.jpg    <root>/test/masks/<stem>.jpg

``FolderPairDataset``: any images folder and masks folder paired by stem
(optionally with a suffix on the mask stem, e.g. ``_mask``).

Images may be ``.jpg .jpeg .png .bmp .tif .tiff .webp`` (any case); files
starting with ``.`` are ignored. Masks are read with
:func:`crackess.data.io.read_mask`, so 0/255, 0/1 and JPEG masks all work.

Every dataset is a sequence of :class:`~crackess.data.sample.Sample` and a
``torch.utils.data.Dataset``. Missing masks, an empty folder or an unknown
split raise :class:`DataError` when the dataset is built; an image and mask of
different sizes raise it when the item is read (call :meth:`verify` to check
every pair up front from the file headers).

Augmentation is deterministic: item ``i`` in epoch ``e`` is transformed with
``numpy.random.default_rng((seed, e, i))``, whichever worker loads it, so a
run can be replayed and DDP ranks never share random streams by accident.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch.utils.data

from ..errors import DataError
from .io import image_size, read_class_map, read_image, read_mask
from .sample import Sample

#: Class-map codes that are labelled as regions rather than crack pixels (PaveSeg's alligator-crack
#: areas, code 150): neither crack nor background, so they are left out of losses and box targets.
IGNORE_CLASSES = (150,)
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
# A mask may exist in several formats only by accident; PNG wins because it is lossless.
_MASK_PREFERENCE = (".png", ".bmp", ".tif", ".tiff", ".webp", ".jpg", ".jpeg")

#: ``transform(sample, rng) -> sample``; see :mod:`crackess.data.augment`.
Transform = Callable[[Sample, np.random.Generator], Sample]


@dataclass(frozen=True)
class Pair:
    """An image file and its mask file."""

    stem: str
    image_path: Path
    mask_path: Path
    source: str


def _index_folder(folder: Path, what: str, preference: Sequence[str] | None = None) -> dict[str, Path]:
    if not folder.is_dir():
        raise DataError(f"{what} folder not found: {folder}")
    found: dict[str, list[Path]] = {}
    for entry in folder.iterdir():
        if entry.name.startswith(".") or not entry.is_file():
            continue
        if entry.suffix.lower() in IMAGE_EXTENSIONS:
            found.setdefault(entry.stem, []).append(entry)
    out: dict[str, Path] = {}
    for stem, paths in found.items():
        if len(paths) == 1:
            out[stem] = paths[0]
        elif preference is not None:
            out[stem] = min(paths, key=lambda p: preference.index(p.suffix.lower()))
        else:
            names = ", ".join(sorted(p.name for p in paths))
            raise DataError(f"{what} folder {folder} has several files for stem {stem!r}: {names}")
    return out


def _preview(items: Sequence[str], limit: int = 5) -> str:
    items = list(items)
    more = f" (+{len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(repr(s) for s in items[:limit]) + more


def _make_pairs(images: dict[str, Path], masks: dict[str, Path], stems: Sequence[str], source: str,
                mask_suffix: str, on_missing_mask: str, where: str) -> tuple[list[Pair], list[str]]:
    pairs, missing = [], []
    for stem in stems:
        m = masks.get(stem + mask_suffix)
        if m is None:
            missing.append(stem)
        else:
            pairs.append(Pair(stem, images[stem], m, source))
    if missing and on_missing_mask == "error":
        raise DataError(
            f"{len(missing)} image(s) in {where} have no mask (looked for <stem>{mask_suffix}.<ext>): "
            f"{_preview(missing)}. Pass on_missing_mask='skip' to leave them out."
        )
    return pairs, missing


class PairDataset(torch.utils.data.Dataset):
    """Base class: a fixed list of image/mask file pairs read on demand.

    Args:
        pairs: the file pairs, in item order.
        name: the dataset's name (used in ``Sample.source`` and errors).
        transform: ``transform(sample, rng) -> sample`` applied to every item.
        seed: base seed of the per-item random generator.
    """

    def __init__(self, pairs: Sequence[Pair], name: str, *, transform: Transform | None = None, seed: int = 0):
        if transform is not None and not callable(transform):
            raise DataError(f"transform must be callable, got {type(transform).__name__}")
        if not pairs:
            raise DataError(f"dataset {name!r} holds no image/mask pairs")
        self.pairs = list(pairs)
        self.name = name
        self.transform = transform
        self.seed = int(seed)
        self.epoch = 0
        self.skipped: list[str] = []

    def __len__(self) -> int:
        return len(self.pairs)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (call once per epoch, like DistributedSampler)."""
        self.epoch = int(epoch)

    @property
    def stems(self) -> list[str]:
        return [p.stem for p in self.pairs]

    def load(self, index: int) -> Sample:
        """Item ``index`` without the transform."""
        pair = self.pairs[index]
        image = read_image(pair.image_path)
        mask = read_mask(pair.mask_path)
        if image.shape[:2] != mask.shape:
            raise DataError(
                f"{pair.source}: image {pair.image_path.name} is {image.shape[1]}x{image.shape[0]} but mask "
                f"{pair.mask_path.name} is {mask.shape[1]}x{mask.shape[0]} (width x height)"
            )
        return Sample(image=image, mask=mask, stem=pair.stem, source=pair.source)

    def __getitem__(self, index: int) -> Sample:
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"dataset indices must be integers, got {type(index).__name__}")
        n = len(self.pairs)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {self.name!r} with {n} items")
        index = int(index) % n
        sample = self.load(index)
        if self.transform is not None:
            rng = np.random.default_rng((self.seed, self.epoch, index))
            sample = self.transform(sample, rng)
            if not isinstance(sample, Sample):
                raise DataError(f"transform returned {type(sample).__name__}, expected Sample")
        return sample

    def verify(self) -> None:
        """Check every pair's sizes from the file headers (no decoding).

        Raises:
            DataError: listing every pair whose image and mask sizes differ,
                or whose files cannot be opened.
        """
        problems = []
        for p in self.pairs:
            try:
                si, sm = image_size(p.image_path), image_size(p.mask_path)
            except OSError as exc:
                problems.append(f"{p.stem}: {exc}")
                continue
            if si != sm:
                problems.append(f"{p.stem}: image {si[0]}x{si[1]} vs mask {sm[0]}x{sm[1]}")
        if problems:
            raise DataError(f"{len(problems)} bad pair(s) in {self.name!r}: " + "; ".join(problems[:10])
                            + (" ..." if len(problems) > 10 else ""))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, {len(self)} items)"


def _check_on_missing(v: str) -> str:
    if v not in ("error", "skip"):
        raise DataError(f"on_missing_mask must be 'error' or 'skip', got {v!r}")
    return v


def _read_split_file(path: Path) -> list[str]:
    stems = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            stems.append(line)
    return stems


class CrackDataset(PairDataset):
    """A set in the ``../shared/data`` layout (module docstring).

    Args:
        root: the set folder (holding ``images/`` and ``masks/``).
        split: a name from ``splits/<split>.txt``, or None for every image.
        transform, seed: see :class:`PairDataset`.
        on_missing_mask: ``"error"`` (default) or ``"skip"`` images without a mask.

    Raises:
        DataError: missing folders, unknown split, split stems without an
            image, images without a mask, or no pairs at all.
    """

    def __init__(self, root: str | os.PathLike, split: str | None = None, *, transform: Transform | None = None,
                 seed: int = 0, on_missing_mask: str = "error"):
        root = Path(root)
        _check_on_missing(on_missing_mask)
        if not root.is_dir():
            raise DataError(f"dataset folder not found: {root}")
        images = _index_folder(root / "images", "images")
        masks = _index_folder(root / "masks", "masks", _MASK_PREFERENCE)
        name = root.name
        if split is None:
            stems = sorted(images)
            source = name
        else:
            avail = self.available_splits(root)
            if split not in avail:
                have = f"available: {', '.join(avail)}" if avail else "this set has no splits/ folder"
                raise DataError(f"unknown split {split!r} for {name!r} ({have})")
            stems = _read_split_file(root / "splits" / f"{split}.txt")
            absent = [s for s in stems if s not in images]
            if absent:
                raise DataError(f"split {split!r} of {name!r} lists {len(absent)} stem(s) with no image: "
                                f"{_preview(absent)}")
            source = f"{name}:{split}"
        if not stems:
            raise DataError(f"no images in {root / 'images'}" if split is None
                            else f"split {split!r} of {name!r} is empty")
        pairs, missing = _make_pairs(images, masks, stems, source, "", on_missing_mask, f"{root / 'images'}")
        super().__init__(pairs, source, transform=transform, seed=seed)
        self.root = root
        self.split = split
        self.skipped = missing
        classes = root / "classes"
        self.class_maps = _index_folder(classes, "classes", _MASK_PREFERENCE) if classes.is_dir() else {}

    def load(self, index: int) -> Sample:
        """Item ``index`` without the transform; ``ignore`` from the class map where the set has one."""
        sample = super().load(index)
        path = self.class_maps.get(sample.stem)
        if path is None:
            return sample
        codes = read_class_map(path)
        if codes.shape != sample.mask.shape:
            raise DataError(f"{self.name}: class map {path.name} is {codes.shape[1]}x{codes.shape[0]} but the mask "
                            f"is {sample.mask.shape[1]}x{sample.mask.shape[0]} (width x height)")
        ignore = np.isin(codes, IGNORE_CLASSES) & ~sample.mask
        return Sample(image=sample.image, mask=sample.mask, stem=sample.stem, source=sample.source,
                      ignore=ignore if ignore.any() else None)

    @staticmethod
    def available_splits(root: str | os.PathLike) -> list[str]:
        d = Path(root) / "splits"
        if not d.is_dir():
            return []
        return sorted(p.stem for p in d.glob("*.txt") if not p.name.startswith("."))


class KhanhhaDataset(PairDataset):
    """Khanhha's crack_segmentation_dataset layout (module docstring).

    Args:
        root: the folder holding ``train/`` and ``test/``.
        split: a subfolder name (``"train"``, ``"test"``), or None for all of
            them, in sorted order.

    Raises:
        DataError: as :class:`CrackDataset`.
    """

    def __init__(self, root: str | os.PathLike, split: str | None = None, *, transform: Transform | None = None,
                 seed: int = 0, on_missing_mask: str = "error"):
        root = Path(root)
        _check_on_missing(on_missing_mask)
        if not root.is_dir():
            raise DataError(f"dataset folder not found: {root}")
        avail = self.available_splits(root)
        if not avail:
            raise DataError(f"{root} is not in the Khanhha layout: no <split>/images and <split>/masks folders")
        if split is not None and split not in avail:
            raise DataError(f"unknown split {split!r} for {root.name!r} (available: {', '.join(avail)})")
        pairs: list[Pair] = []
        skipped: list[str] = []
        for sp in [split] if split is not None else avail:
            d = root / sp
            images = _index_folder(d / "images", "images")
            masks = _index_folder(d / "masks", "masks", _MASK_PREFERENCE)
            if not images:
                raise DataError(f"no images in {d / 'images'}")
            got, missing = _make_pairs(images, masks, sorted(images), f"{root.name}:{sp}", "", on_missing_mask,
                                       str(d / "images"))
            pairs += got
            skipped += missing
        super().__init__(pairs, root.name if split is None else f"{root.name}:{split}", transform=transform,
                         seed=seed)
        self.root = root
        self.split = split
        self.skipped = skipped

    @staticmethod
    def available_splits(root: str | os.PathLike) -> list[str]:
        root = Path(root)
        if not root.is_dir():
            return []
        return sorted(d.name for d in root.iterdir()
                      if d.is_dir() and (d / "images").is_dir() and (d / "masks").is_dir())


class FolderPairDataset(PairDataset):
    """Images and masks in two folders, paired by stem.

    Args:
        images_dir, masks_dir: the two folders.
        mask_suffix: appended to the image stem to find the mask
            (``"_mask"`` pairs ``a.jpg`` with ``a_mask.png``).
        name: dataset name, by default the images folder's parent name.
    """

    def __init__(self, images_dir: str | os.PathLike, masks_dir: str | os.PathLike, *, mask_suffix: str = "",
                 name: str | None = None, transform: Transform | None = None, seed: int = 0,
                 on_missing_mask: str = "error"):
        images_dir, masks_dir = Path(images_dir), Path(masks_dir)
        _check_on_missing(on_missing_mask)
        images = _index_folder(images_dir, "images")
        masks = _index_folder(masks_dir, "masks", _MASK_PREFERENCE)
        if not images:
            raise DataError(f"no images in {images_dir}")
        name = name or images_dir.resolve().parent.name or images_dir.name
        pairs, missing = _make_pairs(images, masks, sorted(images), name, mask_suffix, on_missing_mask,
                                     str(images_dir))
        super().__init__(pairs, name, transform=transform, seed=seed)
        self.skipped = missing


class CombinedDataset(torch.utils.data.Dataset):
    """Several datasets read one after another (items keep their own ``source``)."""

    def __init__(self, datasets: Sequence[PairDataset]):
        if not datasets:
            raise DataError("CombinedDataset needs at least one dataset")
        self.datasets = list(datasets)
        self._offsets = np.cumsum([0] + [len(d) for d in self.datasets])
        self.name = "+".join(d.name for d in self.datasets)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, index: int) -> Sample:
        n = len(self)
        if not isinstance(index, (int, np.integer)):
            raise TypeError(f"dataset indices must be integers, got {type(index).__name__}")
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {self.name!r} with {n} items")
        index = int(index) % n
        k = int(np.searchsorted(self._offsets, index, side="right")) - 1
        return self.datasets[k][index - int(self._offsets[k])]

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def set_epoch(self, epoch: int) -> None:
        for d in self.datasets:
            d.set_epoch(epoch)

    def __repr__(self) -> str:
        return f"CombinedDataset({self.name!r}, {len(self)} items)"


def default_data_roots() -> list[Path]:
    """Folders searched for named sets by :func:`open_dataset`.

    ``$CRACKESS_DATA`` (``os.pathsep``-separated) if set, else the
    ``shared/data`` folder next to the repository checkout.
    """
    env = os.environ.get("CRACKESS_DATA")
    if env:
        return [Path(p) for p in env.split(os.pathsep) if p]
    return [Path(__file__).resolve().parents[3] / "shared" / "data"]


_SPLIT_RE = re.compile(r"[A-Za-z0-9_.\-]+")


def _parse_spec(spec: str) -> tuple[str, str | None]:
    if ":" in spec:
        head, tail = spec.rsplit(":", 1)
        # "C:\\data" is a Windows path, not set "C" split "\\data".
        if head and _SPLIT_RE.fullmatch(tail) and not (len(head) == 1 and head.isalpha()):
            return head, tail
    return spec, None


def _looks_like_path(s: str) -> bool:
    return "/" in s or os.sep in s or s.startswith(".") or s.startswith("~")


def open_dataset(spec: str | os.PathLike | Sequence[str], *, data_root: str | os.PathLike | None = None,
                 transform: Transform | None = None, seed: int = 0,
                 on_missing_mask: str = "error") -> PairDataset | CombinedDataset:
    """Open a dataset from a short spec.

    Spec forms:
        - ``"crack500_448"``: a set by name, searched in ``data_root`` or
          :func:`default_data_roots`; all images.
        - ``"crack500_448:val"``: one split of it.
        - a path (``"path/to/set"`` or ``"path/to/set:train"``): the layout is
          detected: ``images/`` + ``masks/`` -> :class:`CrackDataset`;
          ``<split>/images`` + ``<split>/masks`` -> :class:`KhanhhaDataset`.
        - several specs as a list or joined by commas
          (``"crack500_448:train,uav75:train"``) -> :class:`CombinedDataset`.

    Raises:
        DataError: unknown set name (the message lists the sets found), a
            folder in neither layout, or any error of the dataset classes.
    """
    if isinstance(spec, (list, tuple)):
        specs = [str(s) for s in spec]
    elif isinstance(spec, (str, os.PathLike)):
        s = os.fspath(spec)
        specs = [p.strip() for p in s.split(",") if p.strip()] if not isinstance(spec, os.PathLike) else [s]
    else:
        raise DataError(f"dataset spec must be a str, path or list of them, got {type(spec).__name__}")
    if not specs:
        raise DataError("empty dataset spec")
    kw = dict(transform=transform, seed=seed, on_missing_mask=on_missing_mask)
    opened = [_open_one(s, data_root, kw) for s in specs]
    return opened[0] if len(opened) == 1 else CombinedDataset(opened)


def _open_one(spec: str, data_root, kw) -> PairDataset:
    head, split = _parse_spec(spec)
    path = Path(head).expanduser()
    if _looks_like_path(head) or path.is_dir():
        if not path.is_dir():
            raise DataError(f"dataset folder not found: {path}")
        return _open_path(path, split, kw)
    roots = [Path(data_root)] if data_root is not None else default_data_roots()
    for r in roots:
        if (r / head).is_dir():
            return _open_path(r / head, split, kw)
    known = sorted({d.name for r in roots if r.is_dir() for d in r.iterdir()
                    if d.is_dir() and (d / "images").is_dir()})
    where = ", ".join(str(r) for r in roots)
    raise DataError(f"unknown dataset {head!r}; sets found in {where}: {', '.join(known) or 'none'}")


def _open_path(path: Path, split: str | None, kw) -> PairDataset:
    if (path / "images").is_dir() and (path / "masks").is_dir():
        return CrackDataset(path, split, **kw)
    if KhanhhaDataset.available_splits(path):
        return KhanhhaDataset(path, split, **kw)
    raise DataError(
        f"{path} is in no known layout: expected images/ and masks/ (crackess layout) or "
        "<split>/images and <split>/masks (Khanhha layout)"
    )


__all__ = [
    "IMAGE_EXTENSIONS",
    "Pair",
    "PairDataset",
    "CrackDataset",
    "KhanhhaDataset",
    "FolderPairDataset",
    "CombinedDataset",
    "default_data_roots",
    "open_dataset",
]
