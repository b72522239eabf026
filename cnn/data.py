"""Training subsets of the stimulus pool and a PyTorch IterableDataset that streams them from Parquet shards.

Images are decoded batch by batch from the shards' `image_png` column; only a subset small enough for
`cache_mb` keeps its decoded (resized, uint8) pixels between epochs. Every order and every flip comes from
`rng_for(seed, ..., epoch)`, so epoch e is the same whether or not the run was interrupted before it, and
neither depends on how the pool is split into shards, on whether the subset is cached, or on how many
data-parallel workers share the batches: those are speed settings, not part of the experiment.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq
import torch
from PIL import Image
from torch.utils.data import IterableDataset

from ipe.seeding import rng_for

# ImageNet statistics: the pretrained AlexNet expects them, and they suit every network as well as any.
MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class Source:
    """Chosen rows of a dataset: its shard files in scene order and, per file, the local row indices."""
    files: tuple[str, ...]
    rows: tuple[tuple[int, ...], ...]

    def __len__(self) -> int:
        return sum(len(r) for r in self.rows)


def shard_sizes(files) -> list[int]:
    return [pq.ParquetFile(f).metadata.num_rows for f in files]


def subset_indices(n_pool: int, size: int, seed: int, k: int) -> np.ndarray:
    """Subset k of `size` scenes of the pool, sorted; the whole pool when size == n_pool."""
    if not 0 < size <= n_pool:
        raise ValueError(f"training size {size} must be between 1 and the pool size {n_pool}")
    if size == n_pool:
        return np.arange(n_pool)
    return np.sort(rng_for(seed, "subset", size, k).choice(n_pool, size=size, replace=False))


def make_source(files, indices=None) -> Source:
    """The rows of the pool (global scene indices, default all) as (file, local rows)."""
    files = tuple(str(f) for f in files)
    sizes = shard_sizes(files)
    starts = np.cumsum([0] + sizes)
    idx = np.arange(starts[-1]) if indices is None else np.asarray(indices)
    if len(idx) and (idx.min() < 0 or idx.max() >= starts[-1]):
        raise IndexError(f"scene index out of range 0..{starts[-1] - 1}")
    rows = tuple(tuple(int(i - a) for i in idx[(idx >= a) & (idx < b)]) for a, b in zip(starts[:-1], starts[1:]))
    return Source(files, rows)


def decode(png: bytes, size: int) -> np.ndarray:
    """PNG -> (3, size, size) uint8; Pillow's bilinear resize filters when it shrinks (no aliasing)."""
    img = Image.open(io.BytesIO(png)).convert("RGB")
    if img.size != (size, size):
        img = img.resize((size, size), Image.BILINEAR)
    return np.asarray(img).transpose(2, 0, 1)


def to_input(x: torch.Tensor) -> torch.Tensor:
    """uint8 (N, 3, H, W) -> normalised float input."""
    x = x.float().div_(255.0)
    return (x - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]


def read_rows(file: str, rows, columns=("image_png", "stable")) -> dict:
    """The given local rows of one shard, in the given order, as Python lists per column."""
    table = pq.read_table(file, columns=list(columns))
    return {c: table.column(c).take(np.asarray(rows, dtype=np.int64)).to_pylist() for c in columns}


def iter_in_order(source: Source, size: int, batch_size: int, with_ids: bool = False):
    """Batches (x uint8, fall labels[, scene ids]) in scene order: evaluation. A batch may span shards:
    which images share a batch depends on the scene order alone, not on stimuli.chunk_size (on a CPU a
    network's output for an image can move in its last bit with the batch around it)."""
    columns = ("image_png", "stable", "scene_id") if with_ids else ("image_png", "stable")
    held = {c: [] for c in columns}  # rows read but not yet batched: at most a shard and a batch

    def batch(n):
        x = torch.from_numpy(np.stack([decode(p, size) for p in held["image_png"][:n]]))
        y = torch.tensor([not s for s in held["stable"][:n]], dtype=torch.long)
        ids = held["scene_id"][:n] if with_ids else None
        for c in columns:
            del held[c][:n]
        return (x, y, ids) if with_ids else (x, y)

    for f, rows in zip(source.files, source.rows):
        if not rows:
            continue
        d = read_rows(f, rows, columns)  # one read per shard (compressed bytes); decoding is per batch
        for c in columns:
            held[c] += d[c]
        while len(held["image_png"]) >= batch_size:
            yield batch(batch_size)
    if held["image_png"]:
        yield batch(len(held["image_png"]))


# Items shuffled together when streaming: an epoch visits windows of this many consecutive items of the
# subset (in scene order) in a random order, each shuffled; the PNG bytes of one window are held at a
# time (~4 shards of the paper's 1,000 scenes). A cached subset is ordered the same way.
SHUFFLE_WINDOW = 4096


def batches_per_epoch(n_items: int, batch_size: int) -> int:
    """SGD steps per epoch (the last batch may be short), whatever the number of workers sharing them."""
    return -(-n_items // batch_size)


def rank_slice(n: int, rank: int, world: int) -> slice:
    """Worker `rank`'s share of a batch of n items: consecutive, sizes differing by at most one (an empty
    share when n < world; the worker then adds nothing to that step's gradient)."""
    return slice(rank * n // world, (rank + 1) * n // world)


class TrainStream(IterableDataset):
    """Shuffled, optionally mirrored training batches of a Source for one epoch (`set_epoch` picks it),
    as (x uint8, fall labels, n) with n the size of the whole batch.

    Mirroring a tower left-right keeps its stability, so a random horizontal flip is a label-preserving
    augmentation. With `rank`/`world` the batch of `batch_size` items is split among the data-parallel
    workers (rank_slice): every worker takes a share of every batch, so all step in lockstep, and the
    batches, their order and their flips are the single worker's."""

    def __init__(self, source: Source, size: int, batch_size: int, seed_parts: tuple, augment: bool = True,
                 cache_mb: float = 1024.0, window: int = SHUFFLE_WINDOW, rank: int = 0, world: int = 1):
        if not 0 <= rank < world:
            raise ValueError(f"rank {rank} is not one of world {world}'s workers")
        self.source, self.size, self.batch_size = source, size, batch_size
        self.seed_parts, self.augment, self.window = tuple(seed_parts), augment, window
        self.rank, self.world = rank, world
        self.epoch = 0
        self.cached = len(source) * 3 * size * size <= cache_mb * 2**20
        self._starts = np.cumsum([0] + [len(r) for r in source.rows])  # each shard's first item
        self._pixels = self._labels = None

    def set_epoch(self, epoch: int):
        self.epoch = epoch

    def n_batches(self) -> int:
        return batches_per_epoch(len(self.source), self.batch_size)

    def _fill_cache(self):
        xs, ys = [], []
        for x, y in iter_in_order(self.source, self.size, 256):
            xs.append(x)
            ys.append(y)
        self._pixels, self._labels = torch.cat(xs), torch.cat(ys)

    def _read(self, a: int, b: int):
        """PNG bytes and fall labels of items a..b-1, each shard they lie in read once."""
        pngs, labels = [], []
        for i, (s, e) in enumerate(zip(self._starts[:-1], self._starts[1:])):
            lo, hi = max(a, s), min(b, e)
            if lo < hi:
                d = read_rows(self.source.files[i], self.source.rows[i][lo - s:hi - s])
                pngs += d["image_png"]
                labels += [not st for st in d["stable"]]
        return pngs, labels

    def _items(self, rng):
        """The epoch's items in order: windows of `window` consecutive items in a random order, each
        shuffled. Cached: the items' indices; streamed: (png, label) pairs, one window's bytes at a time."""
        n = len(self.source)
        for a in rng.permutation(np.arange(0, n, self.window)).tolist():
            b = min(a + self.window, n)
            perm = rng.permutation(b - a)
            if self.cached:
                if self._pixels is None:
                    self._fill_cache()
                yield from (a + perm).tolist()
            else:
                pngs, labels = self._read(a, b)
                yield from ((pngs[j], labels[j]) for j in perm.tolist())

    def _load(self, part):
        if self.cached:
            idx = torch.as_tensor(np.asarray(part, dtype=np.int64))
            return self._pixels[idx], self._labels[idx]
        if not part:
            return torch.empty((0, 3, self.size, self.size), dtype=torch.uint8), torch.empty(0, dtype=torch.long)
        return (torch.from_numpy(np.stack([decode(p, self.size) for p, _ in part])),
                torch.tensor([lab for _, lab in part], dtype=torch.long))

    def _parts(self, rng):
        """Lists of batch_size items (the last may be shorter); batches run across window boundaries."""
        part = []
        for item in self._items(rng):
            part.append(item)
            if len(part) == self.batch_size:
                yield part
                part = []
        if part:
            yield part

    def __iter__(self):
        rng = rng_for(*self.seed_parts, "shuffle", self.epoch)
        flips = rng_for(*self.seed_parts, "flip", self.epoch)
        for part in self._parts(rng):
            flip = torch.from_numpy(flips.random(len(part)) < 0.5) if self.augment else None
            share = rank_slice(len(part), self.rank, self.world)  # only this worker's items are decoded
            x, y = self._load(part[share])
            if flip is not None and flip[share].any():
                x = x.clone()
                x[flip[share]] = x[flip[share]].flip(-1)
            yield x, y, len(part)
