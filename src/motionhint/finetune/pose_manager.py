"""The Pose Manager: the relative poses the SSM-VO predicted for the training frames."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from motionhint.errors import FormatError
from motionhint.finetune.vectors import MIRROR, WINDOW, as_numpy

__all__ = ["PoseManager"]


class PoseManager:
    """The relative poses the SSM-VO predicted for the training frames, one store per (sequence, camera side).

    Entry ``k`` of a store holds ``rel_k`` (frames k-1 -> k, float32 6-vector), the loss of the sample that
    produced it (``+inf`` until then) and whether it has been written at all. Memory is ``N * (6 + 1) * 4 + N``
    bytes for a sequence of ``N`` frames.
    """

    def __init__(self, frames_per_store: Mapping[tuple[int, int], int]):
        self._rel: dict[tuple[int, int], np.ndarray] = {}
        self._loss: dict[tuple[int, int], np.ndarray] = {}
        self._filled: dict[tuple[int, int], np.ndarray] = {}
        for key, n in sorted(frames_per_store.items()):
            seq, side = int(key[0]), int(key[1])
            n = int(n)
            if n < 1:
                raise ValueError(f"PoseManager: store {key} needs at least one frame, got {n}")
            self._rel[(seq, side)] = np.zeros((n, 6), dtype=np.float32)
            self._loss[(seq, side)] = np.full(n, np.inf, dtype=np.float32)
            self._filled[(seq, side)] = np.zeros(n, dtype=bool)

    @classmethod
    def for_dataset(cls, dataset: Any) -> "PoseManager":
        """One store for each (sequence, camera side) of a :class:`motionhint.ssmvo.data.TripletDataset`
        (:meth:`~motionhint.ssmvo.data.TripletDataset.store_frames`), each as long as its sequence; with a split
        file the frames it does not list leave entries that no training sample writes."""
        if hasattr(dataset, "store_frames"):
            return cls(dataset.store_frames())
        from motionhint.kitti import KittiOdometry

        kitti = KittiOdometry(dataset.root)
        side = int(getattr(dataset, "side", 2))
        sizes = {}
        for name, number in zip(dataset.sequences, dataset.sequence_numbers):
            sizes[(int(number), side)] = kitti.sequence(name, validate=False).num_frames
        return cls(sizes)

    # -- inspection ------------------------------------------------------------------------------------------------
    def keys(self) -> list[tuple[int, int]]:
        return list(self._rel)

    @staticmethod
    def _sides(side: Any, b: int) -> np.ndarray:
        """``side`` (one camera for every row, or one per row) as ``[b]`` int64."""
        sides = as_numpy(side, np.int64).reshape(-1)
        if sides.size == 1:
            return np.full(b, int(sides[0]), dtype=np.int64)
        if sides.size != b:
            raise ValueError(f"PoseManager: {sides.size} camera sides for {b} rows")
        return sides

    def _key(self, seq: int, side: int) -> tuple[int, int]:
        key = (int(seq), int(side))
        if key not in self._rel:
            raise KeyError(f"PoseManager has no store for sequence {key[0]:02d}, side {key[1]} "
                           f"(stores: {sorted(self._rel)})")
        return key

    def num_frames(self, seq: int, side: int = 2) -> int:
        return int(self._rel[self._key(seq, side)].shape[0])

    def motions(self, seq: int, side: int = 2) -> np.ndarray:
        """A copy of the store's ``[N, 6]`` motions (entry 0 unused)."""
        return self._rel[self._key(seq, side)].copy()

    def losses(self, seq: int, side: int = 2) -> np.ndarray:
        return self._loss[self._key(seq, side)].copy()

    def filled(self, seq: int, side: int = 2) -> np.ndarray:
        return self._filled[self._key(seq, side)].copy()

    @property
    def nbytes(self) -> int:
        return int(sum(self._rel[k].nbytes + self._loss[k].nbytes + self._filled[k].nbytes for k in self._rel))

    def filled_fraction(self) -> float:
        """Share of the entries that can be filled (1..N-1 of each store) that are."""
        total = sum(max(len(f) - 1, 0) for f in self._filled.values())
        done = sum(int(f[1:].sum()) for f in self._filled.values())
        return done / total if total else 0.0

    # -- writing ---------------------------------------------------------------------------------------------------
    def set_motions(self, seq: int, motions: Any, losses: Any = None, side: int = 2) -> None:
        """Overwrite entries ``1..N-1`` with ``motions[N-1, 6]`` (losses default to +inf)."""
        key = self._key(seq, side)
        n = self._rel[key].shape[0]
        m = as_numpy(motions, np.float32)
        if m.shape != (n - 1, 6):
            raise ValueError(f"PoseManager.set_motions: expected [{n - 1}, 6] for sequence {seq:02d}, "
                             f"got {list(m.shape)}")
        if not np.all(np.isfinite(m)):
            raise ValueError(f"PoseManager.set_motions: non-finite motions for sequence {seq:02d}")
        self._rel[key][1:] = m
        self._loss[key][1:] = np.inf if losses is None else as_numpy(losses, np.float32)
        self._filled[key][1:] = True

    def set_entries(self, seq: int, entries: Any, motions: Any, side: int = 2) -> None:
        """Overwrite the listed entries (each in ``1..N-1``) with ``motions[len(entries), 6]``, loss +inf."""
        key = self._key(seq, side)
        n = self._rel[key].shape[0]
        e = as_numpy(entries, np.int64).reshape(-1)
        m = as_numpy(motions, np.float32).reshape(-1, 6)
        if len(m) != len(e):
            raise ValueError(f"PoseManager.set_entries: {len(m)} motions for {len(e)} entries")
        if e.size and (e.min() < 1 or e.max() >= n):
            raise ValueError(f"PoseManager.set_entries: entries must be in 1..{n - 1} for sequence {seq:02d}")
        if not np.all(np.isfinite(m)):
            raise ValueError(f"PoseManager.set_entries: non-finite motions for sequence {seq:02d}")
        self._rel[key][e] = m
        self._loss[key][e] = np.inf
        self._filled[key][e] = True

    def update(self, seqs: Any, frames: Any, rel_prev: Any, rel_next: Any, sample_loss: Any,
               flips: Any = None, side: Any = 2) -> int:
        """Store a batch's predictions where they beat the stored ones; returns the number of entries written.

        Sample ``i`` at frame ``f`` predicted ``rel_prev[i]`` (f-1 -> f, entry f) and ``rel_next[i]`` (f -> f+1,
        entry f+1) with loss ``sample_loss[i]``; each is written only where that loss is strictly lower than the
        entry's. Samples are taken in batch order (an exact tie keeps the earlier one). Flipped samples' motions
        are mirrored back first. Non-finite predictions or losses are never stored. ``side``: the camera of
        every sample, or one per sample (its store is ``(seqs[i], side[i])``).
        """
        seqs = as_numpy(seqs, np.int64).reshape(-1)
        frames = as_numpy(frames, np.int64).reshape(-1)
        prev = as_numpy(rel_prev, np.float32).reshape(-1, 6)
        nxt = as_numpy(rel_next, np.float32).reshape(-1, 6)
        loss = as_numpy(sample_loss, np.float32).reshape(-1)
        b = len(frames)
        if not (len(seqs) == len(prev) == len(nxt) == len(loss) == b):
            raise ValueError(f"PoseManager.update: batch sizes differ ({len(seqs)}, {b}, {len(prev)}, "
                             f"{len(nxt)}, {len(loss)})")
        if flips is not None:
            fl = as_numpy(flips, bool).reshape(-1)
            if len(fl) != b:
                raise ValueError(f"PoseManager.update: {len(fl)} flip flags for {b} samples")
            if fl.any():
                prev = np.where(fl[:, None], prev * MIRROR, prev)
                nxt = np.where(fl[:, None], nxt * MIRROR, nxt)
        sides = self._sides(side, b)
        written = 0
        for i in range(b):
            key = self._key(seqs[i], sides[i])
            rel, stored, filled = self._rel[key], self._loss[key], self._filled[key]
            n = rel.shape[0]
            li = loss[i]
            if not np.isfinite(li):
                continue
            f = int(frames[i])
            for entry, value in ((f, prev[i]), (f + 1, nxt[i])):
                if 1 <= entry < n and li < stored[entry] and np.all(np.isfinite(value)):
                    rel[entry] = value
                    stored[entry] = li
                    filled[entry] = True
                    written += 1
        return written

    # -- reading ---------------------------------------------------------------------------------------------------
    def windows(self, seqs: Any, targets: Any, side: Any = 2) -> tuple[np.ndarray, np.ndarray]:
        """The 19 motions before each target, ``rel[B, 19, 6]`` float32 (entries ``T-19 .. T-1``), and a mask
        ``valid[B]``: the target exists, ``T >= 20`` and all 19 entries are filled (invalid rows are zeros; an
        entry no sample has written, such as a hole left by frames a split file does not list, invalidates every
        window over it). ``side``: one camera for every row, or one per row."""
        seqs = as_numpy(seqs, np.int64).reshape(-1)
        targets = as_numpy(targets, np.int64).reshape(-1)
        if len(seqs) != len(targets):
            raise ValueError(f"PoseManager.windows: {len(seqs)} sequences for {len(targets)} targets")
        b = len(targets)
        out = np.zeros((b, WINDOW - 1, 6), dtype=np.float32)
        valid = np.zeros(b, dtype=bool)
        offs = np.arange(-(WINDOW - 1), 0)
        sides = self._sides(side, b)
        for i in range(b):
            key = self._key(seqs[i], sides[i])
            t = int(targets[i])
            if t < WINDOW or t >= self._rel[key].shape[0]:
                continue
            idx = t + offs
            if self._filled[key][idx].all():
                out[i] = self._rel[key][idx]
                valid[i] = True
        return out, valid

    def start_poses(self, seqs: Any, frames: Any, side: Any = 2) -> tuple[np.ndarray, np.ndarray]:
        """The pose of each frame ``f`` relative to its sequence's frame 0, chained from the stored motions
        ``rel_1 @ ... @ rel_f`` (``[B, 4, 4]`` float64), and whether entries ``1..f`` are all filled (else the
        identity). The "w/o pose centralization" inputs: PPnet sees the poses measured from the start.
        ``side``: one camera for every row, or one per row."""
        from motionhint import geometry

        seqs = as_numpy(seqs, np.int64).reshape(-1)
        frames = as_numpy(frames, np.int64).reshape(-1)
        sides = self._sides(side, len(frames))
        out = np.broadcast_to(np.eye(4), (len(frames), 4, 4)).copy()
        valid = np.zeros(len(frames), dtype=bool)
        pairs = np.stack([seqs, sides], 1) if len(frames) else np.zeros((0, 2), np.int64)
        for seq, cam in np.unique(pairs, axis=0):
            key = self._key(seq, cam)
            rows = np.flatnonzero((seqs == seq) & (sides == cam))
            n = self._rel[key].shape[0]
            f = frames[rows]
            inside = (f >= 0) & (f < n)
            # filled_upto[k]: entries 1..k all filled (k = 0: nothing needed)
            filled = self._filled[key].copy()
            filled[0] = True
            ok_prefix = np.cumprod(filled).astype(bool)
            top = int(f[inside].max()) if inside.any() else 0
            chain = np.broadcast_to(np.eye(4), (top + 1, 4, 4)).copy()
            if top >= 1:
                chain[1:] = _cumprod_se3(geometry.vec_to_se3(self._rel[key][1:top + 1].astype(np.float64)))
            for r, fr, ins in zip(rows, f, inside):
                if ins and ok_prefix[fr]:
                    out[r] = chain[fr]
                    valid[r] = True
        return out, valid

    # -- the initial pass ------------------------------------------------------------------------------------------
    def fill(self, system: Any, dataset: Any, batch_size: int, device: Any = "cpu",
             num_workers: int = 0) -> dict[str, Any]:
        """One pass of the (pre-trained) system over ``dataset`` in eval mode without gradients.

        Every sample's full forward pass is written with :meth:`update`, so its photometric loss decides, as
        during training (the authors' procedure). Use an un-augmented dataset.
        :func:`motionhint.finetune.fill.fill_pose_manager` offers the cheaper pose-network-only pass.
        """
        import torch
        from torch.utils.data import DataLoader

        side = int(getattr(dataset, "side", 2))
        was_training = system.training
        system.eval()
        t0 = time.perf_counter()
        written = 0
        try:
            with torch.no_grad():
                loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
                for batch in loader:
                    batch = _to_device(batch, device)
                    out = system(batch)
                    written += self.update(batch["sequence"], batch["frame"], out.rel_prev, out.rel_next,
                                           out.sample_loss, batch.get("flip"), side=batch.get("side", side))
        finally:
            system.train(was_training)
        return {"mode": "forward", "entries_written": int(written), "filled_fraction": self.filled_fraction(),
                "seconds": time.perf_counter() - t0}

    # -- state -----------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        for (seq, side) in self._rel:
            out[f"{seq}_{side}_rel"] = self._rel[(seq, side)].copy()
            out[f"{seq}_{side}_loss"] = self._loss[(seq, side)].copy()
            out[f"{seq}_{side}_filled"] = self._filled[(seq, side)].copy()
        return out

    def load_state_dict(self, state: Mapping[str, Any], source: str | Path | None = None) -> None:
        for key in self._rel:
            name = f"{key[0]}_{key[1]}"
            try:
                rel = np.asarray(state[f"{name}_rel"], dtype=np.float32)
                loss = np.asarray(state[f"{name}_loss"], dtype=np.float32)
                filled = np.asarray(state[f"{name}_filled"], dtype=bool)
            except KeyError as e:
                raise FormatError(f"Pose Manager state lacks {e.args[0]}", source) from None
            if rel.shape != self._rel[key].shape or loss.shape != self._loss[key].shape \
                    or filled.shape != self._filled[key].shape:
                raise FormatError(f"Pose Manager state of store {name} has the wrong size "
                                  f"({list(rel.shape)} for {list(self._rel[key].shape)})", source)
            self._rel[key][...] = rel
            self._loss[key][...] = loss
            self._filled[key][...] = filled



def _cumprod_se3(M: np.ndarray) -> np.ndarray:
    """Left-to-right cumulative products ``M_0 @ ... @ M_k`` of ``M[n, 4, 4]`` (a log-depth scan)."""
    M = np.array(M, dtype=np.float64)
    d = 1
    while d < len(M):
        M[d:] = M[:-d] @ M[d:]
        d *= 2
    return M


def _to_device(batch: Mapping[str, Any], device: Any) -> dict[str, Any]:
    import torch

    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
