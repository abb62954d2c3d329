"""A DBoW2 vocabulary of binary ORB descriptors: build, look up, write and read (pure numerics, no I/O).

The vocabulary ORB-SLAM2 and ORB-SLAM3 load is a tree of ``k`` branches and ``L`` levels: each node holds a
32-byte ORB descriptor (the bitwise majority of the descriptors clustered under it), the leaves are the
words, and each word carries its inverse document frequency ``log(N / N_i)`` (``N`` training images,
``N_i`` of them contain the word). It is built as DBoW2 builds it (hierarchical k-majority clustering):

* at each node with more than ``k`` descriptors: k-means++ seeding (the first centre uniformly, each next one
  with probability proportional to the squared Hamming distance to the nearest centre chosen), then
  assignment to the nearest centre and majority centres (bit = 1 where at least half the members, rounded
  up, have it) until no assignment changes (or ``max_iterations``);
* a node with at most ``k`` descriptors gets one child per descriptor; a child holding one descriptor, or
  at level ``L``, is a leaf;
* TF-IDF weights from descending every training descriptor through the final tree (as DBoW2's
  ``transform``), internal nodes weight 0.

Everything runs on all nodes of a level at once (packed descriptors viewed as 4 x uint64, Hamming distance
by ``np.bitwise_count``), so a few hundred thousand descriptors with k=10, L=6 take a few minutes at most on
one core (bench/slam_speed.py). The same descriptors, ``k``, ``L`` and seed give the same tree.

The text format (DBoW2's ``saveToTextFile`` as ORB-SLAM ships ``ORBvoc.txt``): a header line
``k L scoring weighting`` (0 0: L1 norm, TF-IDF), then one line per node but the root, in an order where a
parent precedes its children (node id = line number - 1): ``parent_id is_leaf byte_0 ... byte_31 weight``.
No newline after the last node: ORB-SLAM's loader reads until end of file and would take an empty last line
for one more node (whose parent it reads as garbage).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["Vocabulary", "build_vocabulary", "hamming", "to_text", "from_text", "DESCRIPTOR_BYTES"]

DESCRIPTOR_BYTES = 32           # ORB: 256 bits
_SCORING_L1 = 0                 # DBoW2 ScoringType L1_NORM
_WEIGHTING_TF_IDF = 0           # DBoW2 WeightingType TF_IDF


@dataclasses.dataclass
class Vocabulary:
    """Nodes in id order (0 = root; every parent before its children)."""

    k: int
    L: int
    parent: np.ndarray          # [M] int64 (root: -1)
    descriptor: np.ndarray      # [M, 32] uint8 (root: zeros)
    weight: np.ndarray          # [M] float64 (idf at the words, 0 elsewhere)
    is_leaf: np.ndarray         # [M] bool
    scoring: int = _SCORING_L1
    weighting: int = _WEIGHTING_TF_IDF

    @property
    def n_nodes(self) -> int:
        return int(len(self.parent))

    @property
    def n_words(self) -> int:
        return int(np.count_nonzero(self.is_leaf[1:]))

    def depth(self) -> np.ndarray:
        """Level of every node (root 0)."""
        d = np.zeros(self.n_nodes, dtype=np.int64)
        for i in range(1, self.n_nodes):
            d[i] = d[self.parent[i]] + 1
        return d

    def children(self) -> tuple[np.ndarray, np.ndarray]:
        """(order, start): the children of node n are ``order[start[n]:start[n + 1]]`` (in id order)."""
        par = self.parent[1:]
        order = np.argsort(par, kind="stable") + 1
        start = np.searchsorted(par[order - 1], np.arange(self.n_nodes + 1))
        return order.astype(np.int64), start.astype(np.int64)

    def word_ids(self) -> np.ndarray:
        """Word id of every node (-1 for internal nodes): leaves numbered in node order, as ORB-SLAM's loader."""
        w = np.full(self.n_nodes, -1, dtype=np.int64)
        leaves = np.flatnonzero(self.is_leaf)
        leaves = leaves[leaves > 0]
        w[leaves] = np.arange(len(leaves))
        return w

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """The leaf node each descriptor descends to (nearest child at every level; ties: the first child)."""
        return _descend(self, _packed(descriptors))


def _packed(descriptors: np.ndarray) -> np.ndarray:
    d = np.ascontiguousarray(descriptors, dtype=np.uint8)
    if d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(f"descriptors must be [N, {DESCRIPTOR_BYTES}] uint8, got shape {d.shape}")
    return d.view(np.uint64)                                 # [N, 4]


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between packed descriptors (broadcasting over the leading axes; last axis: 4 x uint64)."""
    x = np.bitwise_count(a ^ b)
    return x[..., 0].astype(np.int64) + x[..., 1] + x[..., 2] + x[..., 3]


_BYTE_BITS = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).astype(np.int64)   # [256, 8]


def _majority(packed: np.ndarray, bits_t: np.ndarray, label: np.ndarray, n_labels: int) -> np.ndarray:
    """Bitwise majority (bit set where >= ceil(n/2) members have it) of the descriptors of each label.

    ``bits_t``: [256, N] the descriptors' bits, one row per bit (used when labels are many). With few labels
    the bit counts come from histograms of each byte's values per label (32 bincounts), else from one
    bincount per bit."""
    count = np.bincount(label, minlength=n_labels)
    need = (count + 1) // 2
    if n_labels * 256 <= 4 * len(label):
        B = packed.view(np.uint8)
        ones = np.zeros((n_labels, 256), dtype=np.int64)
        base = label * 256
        for j in range(DESCRIPTOR_BYTES):
            h = np.bincount(base + B[:, j], minlength=n_labels * 256).reshape(n_labels, 256)
            ones[:, 8 * j:8 * j + 8] = h @ _BYTE_BITS
    else:
        ones = np.stack([np.bincount(label, weights=bits_t[j], minlength=n_labels) for j in range(256)], axis=1)
    out = (ones >= need[:, None]) & (count[:, None] > 0)
    return np.packbits(out.astype(np.uint8), axis=1).view(np.uint64)          # [n_labels, 4]


def _distances(P: np.ndarray, C: np.ndarray, group: np.ndarray) -> np.ndarray:
    """[n, k] Hamming distances of each packed descriptor to the k centres of its group (C: [G, k, 4])."""
    k = C.shape[1]
    d = np.empty((len(P), k), dtype=np.int32)
    for c in range(k):
        x = np.bitwise_count(P ^ C[group, c])
        d[:, c] = x[:, 0].astype(np.int32) + x[:, 1] + x[:, 2] + x[:, 3]
    return d


def _seed_centres(packed: np.ndarray, start: np.ndarray, size: np.ndarray, k: int,
                  rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeds of every group (descriptors sorted by group; group g = rows start[g]:start[g]+size[g]).

    Returns [G, k] row indices (a group whose descriptors are all equal repeats its first seed)."""
    G = len(start)
    group = np.repeat(np.arange(G), size)
    seeds = np.zeros((G, k), dtype=np.int64)
    seeds[:, 0] = start + np.minimum((rng.random(G) * size).astype(np.int64), size - 1)
    dmin = hamming(packed, packed[seeds[group, 0]]).astype(np.float64)
    ends = start + size
    for c in range(1, k):
        w = dmin * dmin
        cs = np.cumsum(w)
        lo = np.where(start > 0, cs[np.maximum(start - 1, 0)], 0.0)
        total = cs[ends - 1] - lo
        target = lo + rng.random(G) * total
        pick = np.searchsorted(cs, target, side="right")
        pick = np.clip(pick, start, ends - 1)
        # a group with nothing left to spread over (all remaining distances 0) repeats its previous seed
        pick = np.where(total > 0, pick, seeds[:, c - 1])
        seeds[:, c] = pick
        dmin = np.minimum(dmin, hamming(packed, packed[pick[group]]))
    return seeds


def build_vocabulary(descriptors: np.ndarray, image_ids: np.ndarray, k: int = 10, L: int = 6, seed: int = 0,
                     max_iterations: int = 10) -> Vocabulary:
    """A k-ary, L-level vocabulary of ORB descriptors ``[N, 32] uint8`` from ``image_ids[N]`` training images."""
    packed = _packed(descriptors)
    image_ids = np.asarray(image_ids)
    if len(image_ids) != len(packed):
        raise ValueError("build_vocabulary: one image id per descriptor")
    if not (2 <= k <= 20 and 1 <= L <= 10):
        raise ValueError(f"build_vocabulary: k must be in 2..20 and L in 1..10 (ORB-SLAM's loader), got {k}, {L}")
    if len(packed) == 0:
        raise ValueError("build_vocabulary: no descriptors")
    rng = np.random.default_rng(seed)
    parent = [np.array([-1], dtype=np.int64)]
    desc = [np.zeros((1, 4), dtype=np.uint64)]
    n_nodes = 1
    # the groups of the current level: node id and its descriptors (rows of ``rows``, contiguous per group)
    rows = np.arange(len(packed), dtype=np.int64)
    g_node = np.array([0], dtype=np.int64)
    g_size = np.array([len(packed)], dtype=np.int64)
    for level in range(1, L + 1):
        if len(g_node) == 0:
            break
        g_start = np.concatenate([[0], np.cumsum(g_size)[:-1]]).astype(np.int64)
        small = g_size <= k
        # groups of at most k descriptors: one child per descriptor (leaves below)
        s_rows = np.flatnonzero(np.repeat(small, g_size))
        s_par = np.repeat(g_node[small], g_size[small])
        # larger groups: k-majority clustering
        big = np.flatnonzero(~small)
        b_mask = np.repeat(~small, g_size)
        b_rows_pos = np.flatnonzero(b_mask)
        label_parent = np.zeros(0, dtype=np.int64)
        b_label = np.zeros(0, dtype=np.int64)
        centres = np.zeros((0, 4), dtype=np.uint64)
        if len(big):
            b_size = g_size[big]
            b_start = np.concatenate([[0], np.cumsum(b_size)[:-1]]).astype(np.int64)
            P = packed[rows[b_rows_pos]]
            group = np.repeat(np.arange(len(big)), b_size)
            seeds = _seed_centres(P, b_start, b_size, k, rng)
            C = P[seeds]                                              # [B, k, 4]
            bits_t = np.ascontiguousarray(np.unpackbits(P.view(np.uint8), axis=1).T) if (
                len(big) * k * 256 > 4 * len(P)) else None                # [256, n]
            prev = None
            for _ in range(max_iterations):
                d = _distances(P, C, group)                               # [n, k]
                lab = np.argmin(d, axis=1)
                if prev is not None and np.array_equal(lab, prev):
                    break
                prev = lab
                flat = group * k + lab
                C = _majority(P, bits_t, flat, len(big) * k).reshape(len(big), k, 4)
            lab = np.argmin(_distances(P, C, group), axis=1)
            flat = group * k + lab
            used = np.bincount(flat, minlength=len(big) * k) > 0     # a cluster left empty gets no node
            label_parent = np.repeat(g_node[big], k)[used]
            centres = C.reshape(-1, 4)[used]
            remap = np.cumsum(used) - 1
            b_label = remap[flat]
        # new nodes: the clusters (in group order, then cluster order), then the single descriptors
        n_clusters = len(label_parent)
        new_parent = np.concatenate([label_parent, s_par])
        new_desc = np.concatenate([centres, packed[rows[s_rows]]]) if len(s_rows) or n_clusters else centres
        order = np.argsort(new_parent, kind="stable")               # children of a parent contiguous, parents in id order
        ids = np.empty(len(new_parent), dtype=np.int64)
        ids[order] = n_nodes + np.arange(len(new_parent))
        parent.append(new_parent[order])
        desc.append(new_desc[order])
        n_nodes += len(new_parent)
        # the next level's groups: clusters with more than one descriptor, below level L, in node id order
        if level < L and n_clusters:
            cl_id = ids[:n_clusters]
            sizes = np.bincount(b_label, minlength=n_clusters)
            member = rows[b_rows_pos]
            keep = sizes[b_label] > 1
            mem_node = cl_id[b_label[keep]]
            srt = np.argsort(mem_node, kind="stable")
            rows = member[keep][srt]
            g_node, g_size = np.unique(mem_node[srt], return_counts=True)
            g_size = g_size.astype(np.int64)
        else:
            g_node = np.zeros(0, dtype=np.int64)
            g_size = np.zeros(0, dtype=np.int64)
    par = np.concatenate(parent)
    D = np.concatenate(desc).view(np.uint8).reshape(-1, DESCRIPTOR_BYTES)
    has_child = np.zeros(len(par), dtype=bool)
    has_child[par[1:]] = True
    voc = Vocabulary(k=k, L=L, parent=par, descriptor=D.copy(), weight=np.zeros(len(par)), is_leaf=~has_child)
    # idf of the words, from the training descriptors descended through the final tree
    leaf = _descend(voc, packed)
    _, img = np.unique(image_ids, return_inverse=True)
    n_docs = int(img.max()) + 1
    pairs = np.unique(leaf * n_docs + img)
    n_i = np.bincount(pairs // n_docs, minlength=len(par))
    w = np.zeros(len(par))
    seen = voc.is_leaf & (n_i > 0)
    seen[0] = False
    w[seen] = np.log(n_docs / n_i[seen])
    voc.weight = w
    return voc


def _descend(voc: Vocabulary, packed: np.ndarray) -> np.ndarray:
    order, start = voc.children()
    nodes = np.zeros(len(packed), dtype=np.int64)
    D = np.ascontiguousarray(voc.descriptor).view(np.uint64)
    n_child = start[1:] - start[:-1]
    kmax = int(n_child.max()) if len(n_child) else 0
    for _ in range(voc.L + 1):
        active = np.flatnonzero(n_child[nodes] > 0)
        if len(active) == 0:
            break
        cur = nodes[active]
        idx = start[cur][:, None] + np.arange(kmax)[None, :]           # [a, kmax]
        valid = np.arange(kmax)[None, :] < n_child[cur][:, None]
        idx = np.where(valid, idx, start[cur][:, None])
        ch = order[np.minimum(idx, len(order) - 1)]
        d = hamming(packed[active][:, None, :], D[ch])
        d = np.where(valid, d, np.iinfo(np.int64).max)
        nodes[active] = ch[np.arange(len(active)), np.argmin(d, axis=1)]
    return nodes


# ----------------------------------------------------------------------------------------------------------
# DBoW2's text format
# ----------------------------------------------------------------------------------------------------------

def to_text(voc: Vocabulary) -> str:
    """DBoW2 text: header, then the nodes 1..M-1; no trailing newline."""
    lines = [f"{voc.k} {voc.L} {voc.scoring} {voc.weighting}"]
    D = voc.descriptor
    for i in range(1, voc.n_nodes):
        w = float(voc.weight[i])
        ws = "0" if w == 0.0 else repr(w)
        lines.append(f"{int(voc.parent[i])} {int(voc.is_leaf[i])} " + " ".join(map(str, D[i].tolist())) + f" {ws}")
    return "\n".join(lines)


class VocabularyFormatError(ValueError):
    """A line of a vocabulary text that ORB-SLAM's loader would misread (``line`` is 1-based)."""

    def __init__(self, message: str, line: int):
        super().__init__(f"line {line}: {message}")
        self.line = line
        self.reason = message


def from_text(text: str) -> Vocabulary:
    """Parse DBoW2 text (as :func:`to_text` writes it, or ORB-SLAM's ``ORBvoc.txt``); raises
    :class:`VocabularyFormatError` naming the line at fault."""
    lines = text.split("\n")
    head = lines[0].split()
    if len(head) != 4 or not all(h.lstrip("-").isdigit() for h in head):
        raise VocabularyFormatError(f"header must be 'k L scoring weighting', got {lines[0][:80]!r}", 1)
    k, L, scoring, weighting = (int(h) for h in head)
    if not (0 <= k <= 20 and 1 <= L <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3):
        raise VocabularyFormatError(f"header values out of ORB-SLAM's range (k 0..20, L 1..10, scoring 0..5, "
                                    f"weighting 0..3): {lines[0]!r}", 1)
    body = lines[1:]
    m = len(body) + 1
    parent = np.full(m, -1, dtype=np.int64)
    leaf = np.zeros(m, dtype=bool)
    desc = np.zeros((m, DESCRIPTOR_BYTES), dtype=np.uint8)
    weight = np.zeros(m)
    for i, line in enumerate(body, 1):
        parts = line.split()
        where = i + 1
        if len(parts) != DESCRIPTOR_BYTES + 3:
            what = "an empty line (a trailing newline?)" if not parts else f"{len(parts)} fields"
            raise VocabularyFormatError(f"expected parent, is_leaf, {DESCRIPTOR_BYTES} bytes and a weight "
                                        f"({DESCRIPTOR_BYTES + 3} fields), got {what}", where)
        try:
            p, lf = int(parts[0]), int(parts[1])
            b = [int(x) for x in parts[2:2 + DESCRIPTOR_BYTES]]
            w = float(parts[-1])
        except ValueError as e:
            raise VocabularyFormatError(f"not a number ({e})", where) from None
        if not 0 <= p < i:
            raise VocabularyFormatError(f"parent {p} is not an earlier node (this is node {i})", where)
        if lf not in (0, 1):
            raise VocabularyFormatError(f"is_leaf must be 0 or 1, got {lf}", where)
        if any(not 0 <= x <= 255 for x in b):
            raise VocabularyFormatError("descriptor bytes must be in 0..255", where)
        if not math.isfinite(w):
            raise VocabularyFormatError(f"weight {parts[-1]!r} is not finite", where)
        parent[i], leaf[i], desc[i], weight[i] = p, bool(lf), b, w
    return Vocabulary(k=k, L=L, parent=parent, descriptor=desc, weight=weight, is_leaf=leaf, scoring=scoring,
                      weighting=weighting)
