"""The adaptive skin colour model: a Gaussian in the (Cr, Cb) plane, seeded by the paper's
fixed YCrCb threshold and followed over the frames with exponential forgetting.

Used by :class:`estimators.preprocess.Preprocessor` (the hand mask) and its hand-check
search (docs/estimators.md, "Preprocessing").
"""

from __future__ import annotations

import cv2
import numpy as np


def robust_skin_gaussian(
    crcb: np.ndarray, split_sigma: float = 3.5
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (2,) and covariance (2, 2) of the skin among seed pixels (N, 2) in (Cr, Cb).

    The fixed-threshold seed can contain a skin-hued object (wood, cardboard) touching the
    hand. The seed is split in two clusters (k-means); if they are separated by more than
    ``split_sigma`` pooled standard deviations along the line joining them, they are two
    materials and the redder one (higher Cr: perfused skin) is kept. A continuous spread
    (blanched tips, shading) is not split. Then one 2.5-sigma trimming pass.
    """
    x = np.asarray(crcb, np.float64)
    if x.shape[0] > 4000:
        x = x[:: x.shape[0] // 4000 + 1]
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.1)
    cv2.setRNGSeed(0)
    _, lab, cen = cv2.kmeans(x.astype(np.float32), 2, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    lab = lab.ravel()
    if split_sigma > 0 and min((lab == 0).sum(), (lab == 1).sum()) >= 10:
        d = (cen[1] - cen[0]).astype(np.float64)
        nd = float(np.hypot(*d))
        if nd > 0:
            u = d / nd
            sd = np.sqrt(0.5 * (np.var(x[lab == 0] @ u) + np.var(x[lab == 1] @ u)))
            if nd > split_sigma * max(sd, 0.5):
                keep = int(np.argmax(cen[:, 0]))
                x = x[lab == keep]
    mu = x.mean(axis=0)
    cov = np.cov(x, rowvar=False) + np.eye(2)
    d2 = np.einsum("ni,ij,nj->n", x - mu, np.linalg.inv(cov), x - mu)
    xt = x[d2 < 2.5**2]
    if xt.shape[0] >= 10:
        mu = xt.mean(axis=0)
        cov = np.cov(xt, rowvar=False) + np.eye(2)
    return mu, cov


class SkinModel:
    """Running Gaussian colour model in the (Cr, Cb) plane with exponential forgetting.

    A seed whose colour spread (trace of its covariance) exceeds ``max_var_ratio`` times the
    model's is not blended in: it holds another material (a wooden desk the hand moved next
    to) that the two-cluster split did not separate, and taking it in would widen the model,
    admit more of that material next frame, and so on (seen at 1080p: within 10 frames the
    hand mask doubled into the desk and marker 2 jumped 250 px). ``skipped`` counts them.
    """

    def __init__(
        self, adapt_frames: float, split_sigma: float = 3.5, max_var_ratio: float = 2.0
    ) -> None:
        self.alpha = 1.0 / adapt_frames
        self.split_sigma = split_sigma
        self.max_var_ratio = max_var_ratio
        self.mean: np.ndarray | None = None
        self.cov: np.ndarray | None = None
        self.skipped = 0

    def update(self, crcb: np.ndarray) -> None:
        """Blend in the statistics of seed pixels (N, 2) (Cr, Cb)."""
        if crcb.shape[0] < 20:
            return
        mu, cov = robust_skin_gaussian(crcb, self.split_sigma)
        if self.mean is None:
            self.mean, self.cov = mu, cov
            return
        if np.trace(cov) > self.max_var_ratio * np.trace(self.cov):
            self.skipped += 1
            return
        a = self.alpha
        d = mu - self.mean
        self.mean = self.mean + a * d
        self.cov = (1 - a) * self.cov + a * cov + a * (1 - a) * np.outer(d, d)

    def mask(self, ycrcb: np.ndarray, maha: float, idx: np.ndarray | None = None) -> np.ndarray:
        """uint8 0/1 mask of pixels within ``maha`` Mahalanobis distance of the model.

        Evaluated once per call on the 256 x 256 (Cr, Cb) plane and looked up per pixel
        (8-bit chroma: the same answer as per pixel, several times faster). ``idx``: the
        pixels' ``chroma_index`` when the caller has it already."""
        assert self.mean is not None and self.cov is not None
        return gaussian_mask(ycrcb, self.mean, self.cov, maha, idx)


def chroma_index(ycrcb: np.ndarray) -> np.ndarray:
    """Every pixel's place in a 256 x 256 (Cr, Cb) table: ``Cr * 256 + Cb`` (native ints:
    numpy looks them up faster than narrower ones)."""
    return ycrcb[..., 1].astype(np.intp) * 256 + ycrcb[..., 2]


def gaussian_mask(ycrcb: np.ndarray, mean: np.ndarray, cov: np.ndarray, maha: float,
                  idx: np.ndarray | None = None) -> np.ndarray:
    """uint8 0/1 mask of the pixels within ``maha`` Mahalanobis distance of a (Cr, Cb)
    Gaussian (mean (2,), covariance (2, 2)); see ``SkinModel.mask``. ``idx``: the pixels'
    ``chroma_index`` (computed here when not given)."""
    v = np.arange(256, dtype=np.float32)
    dcr = v[:, None] - np.float32(mean[0])
    dcb = v[None, :] - np.float32(mean[1])
    inv = np.linalg.inv(cov).astype(np.float32)
    d2 = inv[0, 0] * dcr * dcr + (inv[0, 1] + inv[1, 0]) * dcr * dcb + inv[1, 1] * dcb * dcb
    table = (d2 < maha**2).astype(np.uint8).ravel()
    return table[chroma_index(ycrcb) if idx is None else idx]
