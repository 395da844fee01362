"""Zhang-Suen thinning of a 2D binary mask, compiled by numba, visiting only the contour.

The same skeleton as :func:`skimage.morphology.skeletonize` with ``method="zhang"`` (the same
removal rules, :data:`_RULES`; the tests hold it to that, pixel for pixel), at a fraction of
the cost: scikit-image scans every pixel
of the image in each of the some 40 sub-iterations that thin a 40 px wide aorta, while a pixel
can only be removed once one of its 8 neighbours is background. So each sub-iteration here
looks only at the foreground pixels that touch the background (the first from a scan, the
later ones the neighbours of the pixels just removed), and the control loop's two skeletons
(the vessel centerline on a 256 x 256 grid, the guidewire in each region) cost a tenth of
what they did.

Zhang and Suen (1984): a foreground pixel P1 with neighbours P2..P9 (clockwise from north) is
removed in the first sub-iteration if 2 <= B <= 6 (B: foreground neighbours), A == 1 (A: 0 -> 1
transitions around P2..P9, P2), P2 P4 P6 == 0 and P4 P6 P8 == 0; in the second the last two
are P2 P4 P8 == 0 and P2 P6 P8 == 0 (scikit-image adjusts a few patterns, see
:data:`_RULES`). Removals within a sub-iteration are simultaneous; the sub-iterations
alternate until a pair of them removes nothing. Outside the image is background.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["zhang_suen"]

# Neighbour offsets (row, col) P2..P9, clockwise from north; bit k of a pattern is P(k+2).
_DR = np.array([-1, -1, 0, 1, 1, 1, 0, -1], np.int64)
_DC = np.array([0, 1, 1, 1, 0, -1, -1, -1], np.int64)

# Per neighbour pattern (bit k = P(k+2)): 1 removes P1 in the first sub-iteration, 2 in the
# second, 3 in both. These are scikit-image's removal rules (the numbers carried over, so that
# the skeleton is its skeleton, pixel for pixel): the paper's conditions with its adjustments
# in 25 of the 256 patterns, chiefly that the corner of an L whose diagonal neighbour is
# empty goes too, so diagonal runs come out one pixel thin (no staircase pixels with three
# neighbours, which the endpoint analysis would read as junctions).
_RULES = ("0001031100002233000030000000203200000000000000002000202030003032"
          "0301000000000000300000002000000021010000000000002000000030002020"
          "0103010300000003000000000000000200000000000000000000000000000000"
          "0103000100000001100000000000000033030001000000003101000031002000")
_TABLE = np.frombuffer(_RULES.encode(), np.uint8) - np.uint8(ord("0"))


@njit(cache=True)
def _thin(img, table, dr, dc):
    """Thin ``img`` (uint8, 0/1, a zero border of one pixel) in place."""
    h, w = img.shape
    flat = img.reshape(h * w)
    step = np.empty(8, np.int64)                # the neighbours as flat offsets
    for k in range(8):
        step[k] = dr[k] * w + dc[k]
    n_max = h * w
    # Small buffers: a fresh large allocation costs page faults, more than the thinning.
    n_fg = 0
    for f in range(w, n_max - w):
        n_fg += flat[f] != 0
    cand = np.empty(n_fg + 1, np.int32)        # flat indices to look at this sub-iteration
    nxt = np.empty(n_fg + 1, np.int32)
    gone = np.empty(n_fg + 1, np.int32)
    queued = np.zeros(n_max, np.uint8)         # in ``cand`` or in the next list
    last = np.full(n_max, -1, np.int16)        # the pattern a pixel was kept with last time
    n = 0
    for f in range(w, n_max - w):
        if flat[f]:
            for k in range(8):
                if not flat[f + step[k]]:      # on the contour: touches the background
                    cand[n] = f
                    queued[f] = 1
                    n += 1
                    break
    quiet = 0                                   # sub-iterations in a row that removed nothing
    sub = 0
    while quiet < 2:
        bit = 1 if sub % 2 == 0 else 2
        n_gone = 0
        n_keep = 0
        for t in range(n):
            f = cand[t]
            code = 0
            for k in range(8):
                code |= flat[f + step[k]] << k
            if table[code] & bit:
                gone[n_gone] = f
                n_gone += 1
            elif last[f] == code:
                # Kept by both sub-iterations' rules with this pattern: stable until a
                # neighbour goes (which changes the pattern and queues it again).
                queued[f] = 0
            else:
                last[f] = code
                nxt[n_keep] = f
                n_keep += 1
        for t in range(n_gone):
            flat[gone[t]] = 0
            queued[gone[t]] = 0
        for t in range(n_gone):                # the removed pixels' neighbours join the contour
            for k in range(8):
                g = gone[t] + step[k]
                if flat[g] and not queued[g]:  # the zero border is never foreground
                    queued[g] = 1
                    nxt[n_keep] = g
                    n_keep += 1
        cand, nxt = nxt, cand
        n = n_keep
        quiet = quiet + 1 if n_gone == 0 else 0
        sub += 1


def zhang_suen(mask: NDArray) -> NDArray[np.bool_]:
    """The Zhang-Suen skeleton of a 2D mask (nonzero is foreground), a bool array of its shape.
    Raises ValueError for an array that is not 2D."""
    arr = np.asarray(mask)
    if arr.ndim != 2:
        raise ValueError(f"zhang_suen needs a 2D mask, got shape {arr.shape}")
    img = np.zeros((arr.shape[0] + 2, arr.shape[1] + 2), np.uint8)
    img[1:-1, 1:-1] = arr != 0
    _thin(img, _TABLE, _DR, _DC)
    return img[1:-1, 1:-1].astype(bool)
