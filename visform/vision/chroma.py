"""Mark positions without the colour bias of 4:2:0 video.

A mark's sub-pixel centroid weighs its pixels by their colour's projection on
the class's chroma direction (`blobs.soft_centroids`). That direction sums to
zero over B, G, R, so the weights depend on the decoded chroma planes alone.
Video carries chroma at half resolution (4:2:0: H.264, HEVC, MPEG-4, MJPEG):
the decoded chroma is the true chroma blurred by a symmetric kernel (which
leaves a centroid where it was) and displaced wherever the decoder places
its chroma samples elsewhere than the encoder took them (chroma sited left of
the pixel pair, read as centred, moves colour +0.5 px across; real cameras
show up to a pixel each way). That displacement is one constant per video;
luma is full resolution and in place.

`ChromaShift` measures the displacement from the tracked frames and the
tracker subtracts it from every chroma centroid, including those of marks
that differ from their surround in colour only. Each mark that differs from
its surround in luma gives one measurement (`LumaPatches`): the centroid of
its chroma weights minus the centroid of its luma on the same pixels, the
surround's luma and the luma's scale fitted on those pixels (luma ~ a + b x
chroma weight), so no surround level is assumed. The luma is first moved by
the current estimate (and the measurement repeated until the step is under
0.02 px): a centroid on a support cut off-centre from its mark is pulled
towards the support's centre, so the measurement is exact only where luma
and chroma coincide. Guards: a linear fit of some quality (squared
correlation 0.25: real footage gives 0.3-0.55), at least 20 grey levels of
luma contrast; pixels with a channel clipped at 0 or 255 outside the mark's
core (chroma bleeding onto a dark body) give no luma; marks whose partner touches them (touching dots,
halves) count across the pair axis only (along it, the partner's rim leans
on the luma); the component along a mark's motion counts less the faster it
moves (colour trails luma on motion). The last 240 measurements are
combined by Huber-weighted least squares; the shift is applied once it is
at least `engage` (0.1) px, four standard errors and at most 1.5 px
(released below half of `engage`), so frames without a siting error
(lossless renders; JPEG, whose chroma is centred) keep their positions
exactly. Cost: every frame until 60 measurements are held, then one frame
in 32 (about once a second), at most 12 marks a frame, on the tracked path.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from visform.common.types import Points
from visform.vision.blobs import PatchBuffers


MIN_FIT = 0.25           # luma against chroma weight: correlation^2 at least this (0.3-0.55 on real footage)
MIN_CONTRAST = 20.0      # grey levels of luma between a mark and its surround, at least
MAX_SHIFT = 1.5          # px: a larger estimate is no siting error (4:2:0 sites chroma within a pixel)
CLIP_FRACTION = 0.5      # clipped pixels weighing less than this fraction of a mark pixel: no luma


def _clipped_565() -> NDArray[np.bool_]:
    """(2^16,) by BGR565 code: a channel at the bottom or top of its range."""
    code = np.arange(1 << 16)
    b, g, r = code & 31, (code >> 5) & 63, code >> 11
    return (b == 0) | (r == 0) | (g == 0) | (b == 31) | (r == 31) | (g == 63)


_CLIPPED = _clipped_565()


class LumaPatches:
    """The luma of patches `rows` (k,) of `pixels` (b, side, side, 3) uint8,
    whose chroma weights and support `soft_centroids` just left in `buffers`,
    cut to the rows and columns where the supports lie, for luma centroids on
    the same pixels (`centroids`)."""

    def __init__(self, buffers: PatchBuffers, pixels: NDArray[np.uint8], rows: NDArray[np.intp]):
        side = pixels.shape[1]
        support = buffers.support[rows, :side]
        rr, cc = np.flatnonzero(support.any(axis=(0, 2))), np.flatnonzero(support.any(axis=(0, 1)))
        if not rr.size:                 # no support at all: one pixel, which measures nothing
            rr = cc = np.zeros(1, np.intp)
        (r0, r1), (c0, c1) = (rr[0], rr[-1] + 1), (cc[0], cc[-1] + 1)
        k, h, w = len(rows), r1 - r0, c1 - c0
        image = np.ascontiguousarray(pixels[rows, r0:r1, c0:c1]).reshape(k * h, w, 3)
        luma = np.empty((k, h + 1, w), np.float32)                # patches one under the other, a spacer row
        luma[:, :h] = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).reshape(k, h, w)   # BT.601 luma
        luma[:, h] = luma[:, h - 1]
        self.luma, self.shape = luma.reshape(k * (h + 1), w), (k, h + 1, w)
        weights = buffers.weights_patches[rows, r0:r1, c0:c1]
        core = np.einsum("ijk,ijk->i", weights, weights) / np.maximum(weights.sum(axis=(1, 2)), 1e-9)
        # a channel clipped at 0 or 255 (chroma bleeding onto a dark or bright surround) spoils the
        # luma computed back from B, G, R: such pixels outside the mark's core are left out
        code = cv2.cvtColor(image, cv2.COLOR_BGR2BGR565).view(np.uint16).reshape(k, h, w)
        support = support[:, r0:r1, c0:c1] & ~(_CLIPPED.take(code) & (weights < CLIP_FRACTION * core[:, None, None]))
        self.support = support.reshape(k, -1)
        self.w = (weights.reshape(k, -1) * self.support).astype(np.float64)
        self.grid = buffers.grid.reshape(side + 1, side, 3)[r0:r1, c0:c1].reshape(-1, 3).astype(np.float64)
        self.n, self.su, self.sv = (self.support.astype(np.float64) @ self.grid).T
        self.sw, self.sww = self.w.sum(axis=1), np.einsum("ij,ij->i", self.w, self.w)

    def centroids(self, shift: NDArray[np.float64]) -> tuple[Points, NDArray[np.bool_]]:
        """Luma centroids (k, 2) in the patches, the luma moved by `shift`
        (u, v) px (bilinear), and which of them are measurements: the mark
        differs from its surround in luma (fit correlation^2 >= MIN_FIT,
        contrast >= MIN_CONTRAST grey levels). The surround's luma `a` and the
        luma per unit of chroma weight `b` are fitted on the support (luma ~ a
        + b weight; so the luma's mass, in chroma-weight units, is the chroma's)."""
        y = self.luma
        if shift.any():
            move = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
            y = cv2.warpAffine(y, move, y.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        k, h1, w = self.shape
        y = y.reshape(k, h1, w)[:, :-1].reshape(k, -1).astype(np.float64)
        y *= self.support
        w, n = self.w, self.n
        sy, syu, syv = (y @ self.grid).T
        syw, syy = np.einsum("ij,ij->i", y, w), np.einsum("ij,ij->i", y, y)
        with np.errstate(divide="ignore", invalid="ignore"):
            cww, cyw, cyy = n * self.sww - self.sw ** 2, n * syw - self.sw * sy, n * syy - sy * sy
            b = cyw / cww
            a = (sy - b * self.sw) / n
            centre = np.stack([syu - a * self.su, syv - a * self.sv], axis=1) / (sy - a * n)[:, None]
            fit = cyw * cyw / (cww * cyy)
            contrast = np.abs(b) * self.sww / self.sw
        good = (fit >= MIN_FIT) & (contrast >= MIN_CONTRAST) & np.isfinite(centre).all(axis=1)
        return centre, good


class ChromaShift:
    """Online estimate of the chroma planes' displacement from luma, px (u, v).

    `observe` measures it on a frame's marks and holds the measurements (each
    a displacement and its 2 x 2 information matrix, the last `capacity`);
    `shift` is what the tracker subtracts from its chroma centroids:
    zero until the estimate is significant. `estimate`, `stderr` and `samples`
    show what was measured. `sampling` says whether this frame should measure
    (every frame while fewer than `warm` measurements are held, then one frame
    in `every`: the siting is a property of the video, not of the frame), and
    `pick` which marks (at most `most` a frame). `measuring` False: the
    video's siting is not measured (nothing is sampled, the shift stays zero)."""

    def __init__(self, capacity: int = 240, warm: int = 60, every: int = 32, most: int = 12, engage: float = 0.1,
                 motion_px: float = 1.5, huber: float = 1.5, measuring: bool = True):
        self.capacity, self.warm, self.every, self.most = capacity, warm, every, most
        self.engage, self.motion_px, self.huber = engage, motion_px, huber
        self._delta = np.zeros((capacity, 2))
        self._info = np.zeros((capacity, 3))            # information matrices: uu, uv, vv
        self._count = self._next = 0
        self._frames = 0
        self.estimate = np.zeros(2)          # robust weighted least squares over the held measurements
        self.stderr = np.full(2, np.inf)     # its standard errors, px
        self.shift = np.zeros(2)             # applied: the estimate once significant, else zero
        self.engaged = False
        self.sampling = measuring

    @property
    def samples(self) -> int:
        return self._count

    def next_frame(self) -> None:
        """Advance the schedule by one frame (sets `sampling`)."""
        self._frames += 1
        self.sampling = self._count < self.warm or self._frames % self.every == 0

    def pick(self, k: int) -> NDArray[np.intp]:
        """Which of k marks to measure this frame: all, or `most` of them in
        turn from frame to frame (the cost stays bounded with many robots)."""
        if k <= self.most:
            return np.arange(k)
        return (self._frames * self.most + np.arange(self.most)) % k

    def observe(self, chroma: Points, patches: LumaPatches, across: Points | None, motion: Points,
                iterations: int = 3) -> None:
        """Measure the shift on the k marks of `patches`, whose chroma
        centroids (k, 2) are `chroma`: the luma is moved by the current
        estimate and the chroma-minus-luma offsets re-measured (at most
        `iterations` times, until the step is under 0.02 px), so a mark's
        support, cut from its chroma, sees its luma in the same place (a
        centroid on a support off its mark's centre is pulled towards the
        support's). `across` (k, 2): unit vectors across the pair axis for marks
        whose partner touches them (only that component counts), None for none;
        `motion` (k, 2) px per frame of each mark."""
        if len(chroma) == 0:
            return
        info = self.information(across, motion)
        shift = self.estimate.copy()
        for it in range(iterations):
            luma, good = patches.centroids(shift)
            if not good.any():
                return
            offset = chroma[good] - luma[good]           # what is left after moving the luma by `shift`
            j = info[good]
            step = np.linalg.solve(j.sum(axis=0) + 1e-3 * np.eye(2), np.einsum("kcd,kd->c", j, offset))
            if it == iterations - 1 or np.hypot(*step) < 0.02:
                break
            shift = shift + step
        self._add(shift + offset, j)

    def information(self, across: Points | None, motion: Points) -> NDArray[np.float64]:
        """(k, 2, 2) information matrices of k measurements: the unit matrix,
        the component along a mark's motion (k, 2) px per frame weighted by
        motion_px^2 / (motion_px^2 + speed^2), and with `across` (k, 2) only
        the component across the pair axis."""
        speed2 = np.einsum("kc,kc->k", motion, motion)
        slow = self.motion_px ** 2 / (self.motion_px ** 2 + speed2)
        with np.errstate(invalid="ignore", divide="ignore"):
            along = np.where(speed2[:, None] > 0, motion / np.sqrt(speed2)[:, None], 0.0)
        info = np.eye(2)[None] - ((1 - slow)[:, None, None] * along[:, :, None] * along[:, None, :])
        if across is not None:
            nmn = np.einsum("kc,kcd,kd->k", across, info, across)
            info = nmn[:, None, None] * across[:, :, None] * across[:, None, :]
        return info

    def _add(self, delta: Points, info: NDArray) -> None:
        """Hold measurements `delta` (k, 2) with information matrices (k, 2, 2)."""
        k = len(delta)
        if k > self.capacity:
            delta, info, k = delta[-self.capacity:], info[-self.capacity:], self.capacity
        slots = (self._next + np.arange(k)) % self.capacity
        self._delta[slots] = delta
        self._info[slots] = info[:, [0, 0, 1], [0, 1, 1]]          # uu, uv, vv
        self._next = int(slots[-1] + 1) % self.capacity
        self._count = min(self._count + k, self.capacity)
        self._solve()

    def _solve(self, iterations: int = 3) -> None:
        """Huber-weighted least squares over the held measurements (a small
        ridge keeps a direction no measurement sees at zero); scale from the
        median residual; the shift applied once significant."""
        d, (juu, juv, jvv) = self._delta[:self._count], self._info[:self._count].T
        du, dv = d.T
        ru, rv = du - self.estimate[0], dv - self.estimate[1]      # Huber weights about the last estimate
        res = np.sqrt(np.maximum(juu * ru * ru + 2 * juv * ru * rv + jvv * rv * rv, 0.0))
        scale = max(1.4826 * float(np.median(res)), 0.02)
        h = np.minimum(1.0, self.huber * scale / np.maximum(res, 1e-12)) if self.engaged else np.ones(len(d))
        for _ in range(iterations):
            a = np.array([h @ juu, h @ juv, h @ jvv]) + np.array([1e-3, 0.0, 1e-3])
            bu, bv = h @ (juu * du + juv * dv), h @ (juv * du + jvv * dv)
            det = a[0] * a[2] - a[1] * a[1]
            est = np.array([a[2] * bu - a[1] * bv, a[0] * bv - a[1] * bu]) / det
            ru, rv = du - est[0], dv - est[1]
            res = np.sqrt(np.maximum(juu * ru * ru + 2 * juv * ru * rv + jvv * rv * rv, 0.0))
            scale = max(1.4826 * float(np.median(res)), 0.02)  # px: the measurements' spread (MAD)
            h = np.minimum(1.0, self.huber * scale / np.maximum(res, 1e-12))
        a = np.array([h @ juu, h @ juv, h @ jvv]) + np.array([1e-3, 0.0, 1e-3])
        det = a[0] * a[2] - a[1] * a[1]
        cov = scale * scale * np.array([[a[2], -a[1]], [-a[1], a[0]]]) / det
        self.estimate, self.stderr = est, np.sqrt(np.diag(cov))
        size = float(np.hypot(*est))
        # four standard errors: est' cov^-1 est >= 16
        significant = float(est @ np.array([[a[0], a[1]], [a[1], a[2]]]) @ est) / (scale * scale) >= 16.0
        if self.engaged:
            self.engaged = self.engage / 2 <= size <= MAX_SHIFT and significant
        else:
            self.engaged = self.engage <= size <= MAX_SHIFT and significant
        self.shift = est.copy() if self.engaged else np.zeros(2)


def note(est: ChromaShift) -> str:
    """One line on the chroma siting offset a tracker measured and took off its positions."""
    if not est.samples:
        return "chroma siting offset: not measured (no mark differed from its surround in luma)"
    if est.engaged:
        return (f"chroma siting offset taken off positions: ({est.shift[0]:+.2f}, {est.shift[1]:+.2f}) px "
                f"(+- {max(est.stderr):.2f}, {est.samples} marks)")
    return (f"chroma siting offset: none taken off (measured ({est.estimate[0]:+.2f}, {est.estimate[1]:+.2f}) px, "
            f"{est.samples} marks: under {est.engage} px or not significant)")
