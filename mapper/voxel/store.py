"""Sparse voxel store: an Open3D ``HashMap`` of 8x8x8 voxel blocks keyed by integer block
coordinates.

Each block holds, per voxel, the number of hits and the number of misses it received
(int32, value 0 of the hash map, shape ``(2, 512)``), and one int64 stamp: the map version
of the block's last change (value 1). The log-odds of a voxel is
``hits * logit(p_hit) + misses * logit(p_miss)``, clamped only when read. Counting instead
of summing floats keeps every update exactly reversible: removing a frame subtracts the
same integers it added, so the map equals one built without that frame, bit for bit (the
clamp-on-read scheme of the authors' sonar SLAM, with integers instead of floats).

Voxel key ``k`` (int, ``floor(p / resolution)``) lives in block ``k >> 3`` at local
index ``(kx & 7) * 64 + (ky & 7) * 8 + (kz & 7)``.

Open3D pitfalls handled here: ``activate``/``insert`` never overwrite and may rehash (so
buffer indices are re-fetched after them), new blocks are zeroed through the numpy view,
and every write goes through ``value_tensor().numpy()``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mapper._open3d import o3d

BLOCK = 8
BLOCK_VOXELS = BLOCK**3
_SHIFT = 3
_CPU = o3d.core.Device("CPU:0")
_LOCAL = (
    np.stack(
        np.meshgrid(np.arange(BLOCK), np.arange(BLOCK), np.arange(BLOCK), indexing="ij"), axis=-1
    )
    .reshape(-1, 3)
    .astype(np.int32)
)
"""(512, 3) local voxel offsets in the block's linear order."""
#: The same, for readers of exported blocks (``OccupancyMap.export_changes``).
BLOCK_OFFSETS = _LOCAL


def split_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Voxel keys (M, 3) int32 -> block keys (M, 3) int32 and local linear index (M,) int64."""
    bk = keys >> _SHIFT
    loc = keys & (BLOCK - 1)
    lin = (loc[:, 0].astype(np.int64) << 6) | (loc[:, 1].astype(np.int64) << 3) | loc[:, 2]
    return bk, lin


def block_voxel_keys(bkeys: np.ndarray) -> np.ndarray:
    """(T, 3) block keys -> (T, 512, 3) voxel keys."""
    return (bkeys[:, None, :] << _SHIFT) + _LOCAL[None]


@dataclass
class BlockMasks:
    """A set of voxels as blocks: unique block keys (T, 3) int32 and masks (T, 512) bool."""

    bkeys: np.ndarray
    mask: np.ndarray

    @staticmethod
    def empty() -> BlockMasks:
        return BlockMasks(np.zeros((0, 3), np.int32), np.zeros((0, BLOCK_VOXELS), bool))

    def count(self) -> int:
        return int(self.mask.sum())


def _pack(bkeys: np.ndarray) -> np.ndarray:
    b = bkeys.astype(np.int64) + (1 << 20)
    return (b[:, 0] << 42) | (b[:, 1] << 21) | b[:, 2]


def _unpack(packed: np.ndarray) -> np.ndarray:
    m = (1 << 21) - 1
    out = np.stack([(packed >> 42) & m, (packed >> 21) & m, packed & m], axis=1) - (1 << 20)
    return out.astype(np.int32)


def keys_to_blocks(*key_sets: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Voxel key sets (each (M_i, 3) int32, duplicates allowed) -> shared unique block keys
    (T, 3) and one (T, 512) bool mask per set. Duplicates collapse without a per-voxel sort:
    block indices are found through a dense table over the blocks' bounding box when it is
    small, else by sorting the (few) block keys."""
    sizes = [len(k) for k in key_sets]
    if sum(sizes) == 0:
        return np.zeros((0, 3), np.int32), [np.zeros((0, BLOCK_VOXELS), bool) for _ in key_sets]
    allk = np.concatenate(key_sets, axis=0)
    bk, lin = split_keys(allk)
    lo = bk.min(axis=0)
    shape = (bk.max(axis=0) - lo + 1).astype(np.int64)
    n_box = int(np.prod(shape))
    if n_box <= 16_000_000:
        rel = (bk - lo).astype(np.int64)
        flat = (rel[:, 0] * shape[1] + rel[:, 1]) * shape[2] + rel[:, 2]
        touched = np.zeros(n_box, bool)
        touched[flat] = True
        tid = np.flatnonzero(touched)
        table = np.full(n_box, -1, np.int64)
        table[tid] = np.arange(len(tid))
        inv = table[flat]
        rel_t = np.stack(np.unravel_index(tid, tuple(shape)), axis=1)
        bkeys = (rel_t + lo).astype(np.int32)
    else:
        uniq, inv = np.unique(_pack(bk), return_inverse=True)
        bkeys = _unpack(uniq)
    masks = []
    start = 0
    for n in sizes:
        m = np.zeros((len(bkeys), BLOCK_VOXELS), bool)
        m[inv[start : start + n], lin[start : start + n]] = True
        masks.append(m)
        start += n
    return bkeys, masks


def union_blocks(*sets: BlockMasks) -> tuple[np.ndarray, list[np.ndarray]]:
    """Align block sets on the union of their block keys: (U, 3) keys and one (U, 512) mask
    per input set (all-false rows where a set lacks a block)."""
    nonempty = [s for s in sets if len(s.bkeys)]
    if not nonempty:
        return np.zeros((0, 3), np.int32), [np.zeros((0, BLOCK_VOXELS), bool) for _ in sets]
    packed = np.concatenate([_pack(s.bkeys) for s in sets if len(s.bkeys)])
    uniq, inv = np.unique(packed, return_inverse=True)
    out = []
    start = 0
    for s in sets:
        m = np.zeros((len(uniq), BLOCK_VOXELS), bool)
        n = len(s.bkeys)
        if n:
            m[inv[start : start + n]] = s.mask
            start += n
        out.append(m)
    return _unpack(uniq), out


class VoxelStore:
    """Hit/miss counts of 8^3-voxel blocks in an Open3D ``HashMap`` (CPU)."""

    def __init__(self, capacity: int = 256, hashmap: o3d.core.HashMap | None = None) -> None:
        if hashmap is None:
            hashmap = o3d.core.HashMap(
                max(int(capacity), 16),
                o3d.core.int32,
                (3,),
                [o3d.core.int32, o3d.core.int64],
                [(2, BLOCK_VOXELS), (1,)],
                _CPU,
            )
        self._hm = hashmap

    # ----------------------------------------------------------------- raw access
    def counts_view(self) -> np.ndarray:
        """(capacity, 2, 512) int32 zero-copy view: [:, 0] hits, [:, 1] misses."""
        return self._hm.value_tensor(0).numpy()

    def stamps_view(self) -> np.ndarray:
        """(capacity, 1) int64 zero-copy view of the block stamps."""
        return self._hm.value_tensor(1).numpy()

    def n_blocks(self) -> int:
        return int(self._hm.size())

    def active(self) -> tuple[np.ndarray, np.ndarray]:
        """Buffer indices (A,) int64 and block keys (A, 3) int32 of all stored blocks."""
        buf = self._hm.active_buf_indices().numpy().astype(np.int64)
        keys = self._hm.key_tensor().numpy()[buf]
        return buf, keys

    def find(self, bkeys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Buffer indices (T,) int64 and found mask (T,) for block keys (T, 3) int32."""
        if len(bkeys) == 0:
            return np.zeros(0, np.int64), np.zeros(0, bool)
        t = o3d.core.Tensor.from_numpy(np.ascontiguousarray(bkeys, dtype=np.int32))
        buf, found = self._hm.find(t)
        return buf.numpy().astype(np.int64), found.numpy().copy()

    def ensure(self, bkeys: np.ndarray) -> np.ndarray:
        """Buffer indices of block keys (T, 3) (unique), creating zeroed blocks as needed.

        Only the missing keys are activated: Open3D sizes a rehash by the number of keys
        passed to ``activate``, so passing existing keys would inflate the capacity."""
        if len(bkeys) == 0:
            return np.zeros(0, np.int64)
        bkeys = np.ascontiguousarray(bkeys, dtype=np.int32)
        buf, found = self.find(bkeys)
        if found.all():
            return buf
        missing = np.ascontiguousarray(bkeys[~found])
        t = o3d.core.Tensor.from_numpy(missing)
        if self._hm.size() + len(missing) > self._hm.capacity():
            self._hm.reserve(max(2 * int(self._hm.capacity()), int(self._hm.size()) + len(missing)))
        new_buf, new = self._hm.activate(t)
        new_buf = new_buf.numpy()[new.numpy()].astype(np.int64)
        counts, stamps = self.counts_view(), self.stamps_view()
        counts[new_buf] = 0
        stamps[new_buf] = 0
        buf, found = self.find(bkeys)  # a rehash moves every block
        return buf

    # ----------------------------------------------------------------- updates
    def add(
        self,
        bkeys: np.ndarray,
        hit: np.ndarray,
        miss: np.ndarray,
        sign: int,
        stamp: int,
    ) -> None:
        """Add ``sign`` (+1 or -1) hits where ``hit`` and misses where ``miss`` ((T, 512)
        bool) in blocks ``bkeys`` (T, 3), unique. Subtraction never creates blocks and
        floors counts at zero (only reachable after a manual clear)."""
        if len(bkeys) == 0:
            return
        if sign > 0:
            buf = self.ensure(bkeys)
        else:
            buf, found = self.find(bkeys)
            buf, hit, miss = buf[found], hit[found], miss[found]
            if len(buf) == 0:
                return
        counts = self.counts_view()
        if sign > 0:
            # Only the blocks with hits have their hit row touched (a frame's points fill
            # a few blocks; its carved misses fill hundreds).
            counts[buf, 1] += miss.view(np.int8)
            with_hits = np.flatnonzero(hit.any(axis=1))
            if len(with_hits):
                counts[buf[with_hits], 0] += hit[with_hits].view(np.int8)
        else:
            block = counts[buf]
            block[:, 0] -= hit.view(np.int8)
            block[:, 1] -= miss.view(np.int8)
            np.maximum(block, 0, out=block)
            counts[buf] = block
        self.stamps_view()[buf, 0] = stamp

    def add_counts(self, bkeys: np.ndarray, counts: np.ndarray, stamp: int) -> None:
        """Add hit/miss counts (T, 2, 512) int32 to blocks ``bkeys`` (T, 3), unique,
        creating them as needed."""
        if len(bkeys) == 0:
            return
        buf = self.ensure(bkeys)
        view = self.counts_view()
        view[buf] += counts
        self.stamps_view()[buf, 0] = stamp

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """(M, 2) int32 hit/miss counts of voxel keys (M, 3) int32; zeros where unstored."""
        out = np.zeros((len(keys), 2), np.int32)
        if len(keys) == 0:
            return out
        bk, lin = split_keys(keys)
        buf, found = self.find(bk)
        if found.any():
            counts = self.counts_view()
            out[found] = counts[buf[found], :, lin[found]]
        return out

    def zero(self, buf: np.ndarray, mask: np.ndarray, stamp: int) -> int:
        """Forget the voxels ``mask`` ((T, 512) bool) of blocks ``buf``; returns how many
        known voxels became unknown."""
        if len(buf) == 0:
            return 0
        counts = self.counts_view()
        block = counts[buf]
        known = (block[:, 0] + block[:, 1]) > 0
        n = int((known & mask).sum())
        block[:, 0][mask] = 0
        block[:, 1][mask] = 0
        counts[buf] = block
        self.stamps_view()[buf, 0] = stamp
        return n

    def erase_empty(self) -> int:
        """Drop blocks without any evidence; returns the number of blocks erased."""
        buf, keys = self.active()
        if len(buf) == 0:
            return 0
        empty = ~self.counts_view()[buf].any(axis=(1, 2))
        if empty.any():
            t = o3d.core.Tensor.from_numpy(np.ascontiguousarray(keys[empty]))
            self._hm.erase(t)
        return int(empty.sum())

    def clone(self) -> VoxelStore:
        return VoxelStore(hashmap=self._hm.clone())

    def nbytes(self) -> int:
        """Bytes held by the key and value buffers (capacity, not just active blocks)."""
        cap = int(self._hm.capacity())
        return cap * (3 * 4 + 2 * BLOCK_VOXELS * 4 + 8)

    def export(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of (block keys (A, 3), counts (A, 2, 512), stamps (A,)) of stored blocks."""
        buf, keys = self.active()
        return keys.copy(), self.counts_view()[buf].copy(), self.stamps_view()[buf, 0].copy()

    @classmethod
    def from_arrays(cls, bkeys: np.ndarray, counts: np.ndarray, stamps: np.ndarray) -> VoxelStore:
        store = cls(capacity=max(2 * len(bkeys), 4096))
        buf = store.ensure(bkeys)
        store.counts_view()[buf] = counts
        store.stamps_view()[buf, 0] = stamps
        return store
