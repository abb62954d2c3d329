"""Training samples for the SSM-VO systems: frame triplets of KITTI-layout sequences.

A sample is the target frame ``t`` of one sequence with its neighbours (``frame_ids``, by default
``(-1, 0, 1)``), every image resized to ``height x width`` with ``cv2.INTER_AREA``. Items are dicts:

``images``      float32 ``[F, 3, H, W]`` in [0, 1], frames in ``frame_ids`` order (what the losses compare)
``images_aug``  the same frames colour-jittered (what the networks see); identical to ``images`` when the
                sample draws no jitter
``K``, ``K_inv`` float32 ``[3, 3]``: the camera matrix at ``(H, W)`` (cx mirrored when flipped)
``sequence``    the sequence number (``int("09") == 9``), ``side`` the camera (2 or 3), ``frame`` the target
                frame index, ``flip`` a bool

Augmentation (MonoDepth2's): a horizontal flip with p = 0.5, and with p = 0.5 a colour jitter (brightness,
contrast and saturation factors in [0.8, 1.2], hue shift in [-0.1, 0.1], applied in a random order); the same
flip and jitter apply to all frames of a sample. Every random draw of sample ``i`` in epoch ``e`` comes from
a generator seeded by ``(seed, e, i)``, so a sample does not depend on which worker process loads it, on the
number of workers, or on where a run was resumed. Indices may be plain ints (the epoch set by
:meth:`TripletDataset.set_epoch`) or ``(epoch, index)`` pairs (what the trainer's sampler yields, so that
persistent worker processes need no epoch update).

Caching: ``cache=False`` decodes the PNGs for every sample; ``cache=True`` keeps each resized frame a
process has decoded (per worker process; persistent workers keep theirs across epochs); ``cache="memory"``
decodes every frame once, in the constructor, into one uint8 array that forked worker processes share.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from motionhint.errors import DatasetError

__all__ = ["TripletDataset", "training_dataset", "load_image_resized", "color_jitter", "JitterParams",
           "draw_augmentation", "flip_intrinsics", "worker_init", "prepare_fork", "sample_generator"]

BRIGHTNESS = 0.2
CONTRAST = 0.2
SATURATION = 0.2
HUE = 0.1
P_FLIP = 0.5
P_JITTER = 0.5


# --------------------------------------------------------------------------------------------------------------
# image I/O (the edge)
# --------------------------------------------------------------------------------------------------------------

def load_image_resized(path: str | Path, height: int, width: int) -> np.ndarray:
    """Read an image file as ``[height, width, 3]`` uint8 RGB (``cv2.INTER_AREA`` when resizing)."""
    sys.audit("motionhint.read", str(path))     # OpenCV reads without Python's open (motionhint.stage)
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        what = "image file is missing" if not Path(path).exists() else "cannot decode the image file"
        raise DatasetError(what, path)
    if img.shape[0] != height or img.shape[1] != width:
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def prepare_fork() -> None:
    """Call in the parent before forking loader workers: OpenCV's thread pool does not survive ``fork``.

    A forked child that touches a pool its parent had started (any multi-threaded cv2 call, or
    ``cv2.setNumThreads``) can wait forever on the pool's dead threads. With threading off in the parent
    before the fork, the children inherit a pool they never use. (Decoding stays parallel: one frame per
    worker process or per Python thread.)
    """
    cv2.setNumThreads(0)


def worker_init(_worker_id: int = 0) -> None:
    """DataLoader worker set-up: one torch thread each (the main process owns the cores), SIGTERM left to the
    parent (see :func:`prepare_fork` for OpenCV).

    A SIGTERM sent to the whole process group (a terminal, DVC) must reach the trainer, which finishes its
    step and checkpoints; a worker that died first would make that last step fail.
    """
    import signal

    torch.set_num_threads(1)
    try:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    except (ValueError, OSError):  # pragma: no cover - not the main thread
        pass


# --------------------------------------------------------------------------------------------------------------
# augmentation (pure numerics)
# --------------------------------------------------------------------------------------------------------------

class JitterParams:
    """One draw of the colour jitter: factors, hue shift and the order of the four operations."""

    __slots__ = ("brightness", "contrast", "saturation", "hue", "order")

    def __init__(self, brightness: float, contrast: float, saturation: float, hue: float,
                 order: Sequence[int]):
        self.brightness = float(brightness)
        self.contrast = float(contrast)
        self.saturation = float(saturation)
        self.hue = float(hue)
        self.order = tuple(int(o) for o in order)

    def __repr__(self) -> str:
        return (f"JitterParams(brightness={self.brightness:.4f}, contrast={self.contrast:.4f}, "
                f"saturation={self.saturation:.4f}, hue={self.hue:.4f}, order={self.order})")


def sample_generator(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator of every random draw of sample ``index`` in ``epoch``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(epoch), int(index)]))


def draw_augmentation(rng: np.random.Generator) -> tuple[bool, JitterParams | None]:
    """``(flip, jitter or None)`` drawn in a fixed order (flip, jitter?, factors, order)."""
    flip = bool(rng.random() < P_FLIP)
    do_jitter = bool(rng.random() < P_JITTER)
    b = rng.uniform(1.0 - BRIGHTNESS, 1.0 + BRIGHTNESS)
    c = rng.uniform(1.0 - CONTRAST, 1.0 + CONTRAST)
    s = rng.uniform(1.0 - SATURATION, 1.0 + SATURATION)
    h = rng.uniform(-HUE, HUE)
    order = rng.permutation(4)
    return flip, (JitterParams(b, c, s, h, order) if do_jitter else None)


def _gray(x: torch.Tensor) -> torch.Tensor:
    """ITU-R 601-2 luma of ``[..., 3, H, W]`` -> ``[..., 1, H, W]``."""
    return (0.299 * x[..., 0:1, :, :] + 0.587 * x[..., 1:2, :, :] + 0.114 * x[..., 2:3, :, :])


def _blend(a: torch.Tensor, b: torch.Tensor, ratio: float) -> torch.Tensor:
    return (ratio * a + (1.0 - ratio) * b).clamp_(0.0, 1.0)


def _rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    r, g, b = x[..., 0, :, :], x[..., 1, :, :], x[..., 2, :, :]
    maxc = torch.maximum(torch.maximum(r, g), b)
    minc = torch.minimum(torch.minimum(r, g), b)
    delta = maxc - minc
    has = delta > 0
    s = torch.where(maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc))
    d = torch.where(has, delta, torch.ones_like(delta))
    rc, gc, bc = (maxc - r) / d, (maxc - g) / d, (maxc - b) / d
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(has, torch.remainder(h / 6.0, 1.0), torch.zeros_like(h))
    return torch.stack([h, s, maxc], dim=-3)


def _hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    h, s, v = x[..., 0, :, :], x[..., 1, :, :], x[..., 2, :, :]
    h6 = h * 6.0
    i = torch.floor(h6)
    f = h6 - i
    i = torch.remainder(i.to(torch.int64), 6)
    p = v * (1.0 - s)
    q = v * (1.0 - s * f)
    t = v * (1.0 - s * (1.0 - f))
    # sector k: (r, g, b)
    table_r = torch.stack([v, q, p, p, t, v], 0)
    table_g = torch.stack([t, v, v, q, p, p], 0)
    table_b = torch.stack([p, p, t, v, v, q], 0)
    idx = i.unsqueeze(0)
    r = torch.gather(table_r, 0, idx)[0]
    g = torch.gather(table_g, 0, idx)[0]
    b = torch.gather(table_b, 0, idx)[0]
    return torch.stack([r, g, b], dim=-3)


def color_jitter(x: torch.Tensor, p: JitterParams) -> torch.Tensor:
    """Apply one jitter draw to float images ``[..., 3, H, W]`` in [0, 1] (each image its own mean/gray)."""
    out = x.clone()
    for op in p.order:
        if op == 0:
            out = (out * p.brightness).clamp_(0.0, 1.0)
        elif op == 1:
            mean = _gray(out).mean(dim=(-3, -2, -1), keepdim=True)
            out = _blend(out, mean, p.contrast)
        elif op == 2:
            out = _blend(out, _gray(out), p.saturation)
        elif op == 3:
            if p.hue != 0.0:
                hsv = _rgb_to_hsv(out)
                hsv = torch.stack([torch.remainder(hsv[..., 0, :, :] + p.hue, 1.0),
                                   hsv[..., 1, :, :], hsv[..., 2, :, :]], dim=-3)
                out = _hsv_to_rgb(hsv).clamp_(0.0, 1.0)
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """The camera matrix of the horizontally mirrored image: ``cx -> (width - 1) - cx``.

    A pixel at column ``u`` (pixel centres at integer columns) moves to ``width - 1 - u``; ``fx`` stays
    positive because the mirrored image is what a camera with the same focal length would see of the
    mirrored scene.
    """
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, 2] = (width - 1) - K[0, 2]
    return K


# --------------------------------------------------------------------------------------------------------------
# the dataset
# --------------------------------------------------------------------------------------------------------------

class TripletDataset(Dataset):
    """Every frame of the listed sequences that has all its neighbours ``frame_ids`` (see the module doc), or
    the samples of a split file.

    ``split_file`` (MonoDepth2's ``<folder> <frame> <side>`` lines, :mod:`motionhint.splits`): the samples are
    the file's lines in file order, on the camera each names (``l``: image_2, ``r``: image_3); frames it does
    not list are not trained on. Every sequence it names must be in ``sequences`` and every one of
    ``sequences`` must have a sample, and each sample needs its neighbours, else a DatasetError names the file
    and the line. Without it: camera ``side``, every frame with its neighbours (the frames of one sequence in
    order, the sequences in the order given).

    The samples fall into stores, one per (sequence, camera side) (:attr:`stores`, in sorted order with a split
    file, else the order of ``sequences``): each store has its frames, its camera matrix and its own
    Pose Manager store (:meth:`motionhint.finetune.pose_manager.PoseManager.for_dataset`). Items carry their
    ``side``.

    ``intrinsics``: ``calib`` (the sequence's calib.txt, P2 or P3) or ``monodepth2`` (MonoDepth2's fixed
    normalised K for every sequence and side, :func:`motionhint.splits.monodepth2_intrinsics`).
    """

    def __init__(self, root: str | Path, sequences: Sequence[str], height: int, width: int, augment: bool,
                 cache: bool | str = False, side: int = 2, frame_ids: Sequence[int] = (-1, 0, 1),
                 seed: int = 0, split_file: str | Path | None = None, intrinsics: str = "calib"):
        from motionhint.kitti import KittiOdometry
        from motionhint.splits import INTRINSICS, SIDE_LETTERS, monodepth2_intrinsics, read_split_file

        if cache not in (False, True, "memory"):
            raise DatasetError(f"cache must be false, true or 'memory', got {cache!r}", root)
        ids = tuple(int(f) for f in frame_ids)
        if 0 not in ids or len(set(ids)) != len(ids) or list(ids) != sorted(ids):
            raise DatasetError(f"frame_ids must be increasing, distinct and contain 0, got {list(frame_ids)}", root)
        if height <= 0 or width <= 0:
            raise DatasetError(f"image size must be positive, got {height}x{width}", root)
        if not sequences:
            raise DatasetError("no sequences listed", root)
        if intrinsics not in INTRINSICS:
            raise DatasetError(f"intrinsics must be one of {', '.join(INTRINSICS)}, got {intrinsics!r}", root)
        self.root = Path(root)
        self.height = int(height)
        self.width = int(width)
        self.augment = bool(augment)
        self.cache_mode = cache
        self.side = int(side)
        self.frame_ids = ids
        self.seed = int(seed)
        self.epoch = 0
        self.intrinsics_mode = intrinsics
        self.split = read_split_file(split_file) if split_file is not None else None

        kitti = KittiOdometry(self.root)
        self.sequences: list[str] = []
        self.sequence_numbers: list[int] = []
        seqs: dict[int, Any] = {}
        for name in sequences:
            name = str(name)
            try:
                number = int(name)
            except ValueError:
                raise DatasetError(f"sequence name '{name}' is not a number", self.root / "sequences") from None
            seqs[number] = kitti.sequence(name)
            self.sequences.append(name)
            self.sequence_numbers.append(number)
        lo, hi = -min(ids), max(ids)
        if self.split is None:
            store_keys = [(number, self.side) for number in self.sequence_numbers]
        else:
            sp = self.split
            unknown = np.flatnonzero(~np.isin(sp.sequence, self.sequence_numbers))
            if unknown.size:
                i = int(unknown[0])
                raise DatasetError(f"the split lists sequence {int(sp.sequence[i]):02d}, which is not one of the "
                                   f"training sequences {self.sequences}", sp.path, int(sp.line[i]))
            empty = [n for n in self.sequences if int(n) not in set(sp.sequence.tolist())]
            if empty:
                raise DatasetError(f"the split has no sample of training sequence(s) {', '.join(empty)}", sp.path)
            store_keys = sp.stores()
        self.stores: list[tuple[int, int]] = list(store_keys)
        self._paths: list[list[str]] = []          # per store, one path per frame
        self._offsets: list[int] = []              # first global frame id of each store
        Ks, samples = [], []
        total = 0
        for key in self.stores:
            number, cam = key
            seq = seqs[number]
            n = int(seq.num_frames_of(cam))
            paths = [str(seq.image_path(i, side=cam)) for i in range(n)]
            missing = next((p for p in paths if not os.path.exists(p)), None)
            if missing is not None:
                raise DatasetError("image file is missing", missing)
            if intrinsics == "monodepth2":
                K = monodepth2_intrinsics(self.height, self.width)
            else:
                K = np.asarray(seq.intrinsics(self.height, self.width, side=cam), dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < 1e-12:
                raise DatasetError(f"bad camera matrix for sequence {seq.name}, camera {cam}: {K.tolist()}",
                                   seq.path)
            self._paths.append(paths)
            self._offsets.append(total)
            Ks.append(K)
            if self.split is None:
                for t in range(lo, n - hi):
                    samples.append((len(self._paths) - 1, t))
            total += n
        if self.split is not None:
            sp = self.split
            index = {key: i for i, key in enumerate(self.stores)}
            for seq_no, t, cam, line in zip(sp.sequence.tolist(), sp.frame.tolist(), sp.side.tolist(),
                                            sp.line.tolist()):
                si = index[(seq_no, cam)]
                n = len(self._paths[si])
                if t - lo < 0 or t + hi >= n:
                    raise DatasetError(f"frame {t} of sequence {seq_no:02d} ({SIDE_LETTERS[cam]}, image_{cam}) lacks "
                                       f"its neighbours {[t + o for o in ids]}: the sequence has frames 0..{n - 1}",
                                       sp.path, line)
                samples.append((si, t))
        if not samples:
            raise DatasetError(f"no frame of {list(sequences)} has all neighbours {list(ids)}", self.root)
        self.samples = np.asarray(samples, dtype=np.int64)   # [M, 2]: store index, target frame
        self._K = np.stack(Ks)                                 # [S, 3, 3] float64, per store
        self._num_frames_total = total
        self._lazy: dict[tuple[int, int], np.ndarray] = {}
        self._store: np.ndarray | None = None
        if cache == "memory":
            self._store = self._build_store()

    @property
    def sides(self) -> list[int]:
        """The camera sides the samples use, sorted."""
        return sorted({cam for _, cam in self.stores})

    def store_frames(self) -> dict[tuple[int, int], int]:
        """``{(sequence, side): number of frames}`` of every store (the Pose Manager's sizes)."""
        return {key: len(paths) for key, paths in zip(self.stores, self._paths)}

    def store_targets(self) -> dict[tuple[int, int], np.ndarray]:
        """``{(sequence, side): sorted target frames}``: which frames of each store are samples."""
        out = {}
        for si, key in enumerate(self.stores):
            out[key] = np.sort(self.samples[self.samples[:, 0] == si, 1])
        return out

    # -- frames -------------------------------------------------------------------------------------------------
    def _build_store(self) -> np.ndarray:
        store = np.empty((self._num_frames_total, self.height, self.width, 3), dtype=np.uint8)
        jobs = [(self._offsets[si] + f, p) for si, paths in enumerate(self._paths) for f, p in enumerate(paths)]

        def load(job: tuple[int, str]) -> None:
            store[job[0]] = load_image_resized(job[1], self.height, self.width)

        threads = max(1, min(8, os.cpu_count() or 1))
        with ThreadPoolExecutor(threads) as pool:
            for _ in pool.map(load, jobs):
                pass
        return store

    def frame(self, si: int, f: int) -> np.ndarray:
        """The resized uint8 RGB frame ``f`` of store ``si`` (the ``si``-th listed sequence without a split)."""
        if self._store is not None:
            return self._store[self._offsets[si] + f]
        if self.cache_mode is True:
            key = (si, f)
            img = self._lazy.get(key)
            if img is None:
                img = load_image_resized(self._paths[si][f], self.height, self.width)
                self._lazy[key] = img
            return img
        return load_image_resized(self._paths[si][f], self.height, self.width)

    def intrinsics(self, si: int) -> np.ndarray:
        return self._K[si].copy()

    # -- Dataset ---------------------------------------------------------------------------------------------------
    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    def __getitem__(self, index: Any) -> dict[str, Any]:
        if isinstance(index, (tuple, list)):
            epoch, index = int(index[0]), int(index[1])
        else:
            epoch, index = self.epoch, int(index)
        if index < 0 or index >= len(self):
            raise IndexError(f"sample {index} out of range (dataset of {len(self)})")
        si, t = (int(v) for v in self.samples[index])
        frames = np.stack([self.frame(si, t + o) for o in self.frame_ids])          # [F, H, W, 3] uint8
        images = torch.from_numpy(frames).permute(0, 3, 1, 2).to(torch.float32).div_(255.0)
        K = self._K[si]
        flip, jitter = False, None
        if self.augment:
            flip, jitter = draw_augmentation(sample_generator(self.seed, epoch, index))
        if flip:
            images = torch.flip(images, dims=[-1]).contiguous()
            K = flip_intrinsics(K, self.width)
        images_aug = color_jitter(images, jitter) if jitter is not None else images.clone()
        K32 = torch.from_numpy(np.asarray(K, dtype=np.float32))
        K_inv = torch.from_numpy(np.linalg.inv(K).astype(np.float32))
        return {
            "images": images,
            "images_aug": images_aug,
            "K": K32,
            "K_inv": K_inv,
            "sequence": self.stores[si][0],
            "side": self.stores[si][1],
            "frame": t,
            "flip": flip,
        }

    def describe(self) -> dict[str, Any]:
        out = {"root": str(self.root), "sequences": list(self.sequences), "samples": len(self),
               "height": self.height, "width": self.width, "augment": self.augment,
               "cache": self.cache_mode, "side": self.side, "frame_ids": list(self.frame_ids)}
        if self.split is not None or self.intrinsics_mode != "calib":
            out.update(split_file=None if self.split is None else str(self.split.path),
                       split_digest=None if self.split is None else self.split.digest, sides=self.sides,
                       intrinsics=self.intrinsics_mode)
        return out


def training_dataset(dataset: Any, system: str, height: int, width: int, *, augment: bool,
                     cache: bool | str = False, seed: int = 0) -> TripletDataset:
    """The training set of phases 1 and 3 from the ``dataset`` params section
    (:class:`motionhint.shared_params.DatasetParams`): ``root``, ``train_sequences``, ``split_file`` and the
    intrinsics of ``system`` (``dataset.intrinsics``, :func:`motionhint.splits.intrinsics_mode`)."""
    from motionhint.splits import intrinsics_mode

    return TripletDataset(dataset.root, list(dataset.train_sequences), height, width, augment=augment, cache=cache,
                          seed=seed, split_file=dataset.split_file,
                          intrinsics=intrinsics_mode(dataset.intrinsics, system))
