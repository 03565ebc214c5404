"""White-marker detection by threshold + Laplacian of Gaussian (after Lin et al., WACV 2017).

For every frame:

1. response ``R = -sigma^2 * (LoG(frame) - LoG(background))`` (scale-normalised, so a bright blob
   gives a positive peak in grey levels), clipped to ``[0, 255]``; the background's LoG is computed once;
2. an iterative threshold on the histogram of the positive responses:
   ``T <- 0.6 * mean(R < T) + 0.4 * mean(R >= T)`` until it settles (never below ``min_response``);
3. connected components of ``R > T``; those smaller than ``min_area`` pixels are removed;
4. sub-pixel centroids, weighted by the background-subtracted intensity; a component with several
   LoG peaks and a dip in intensity between them (two markers whose blobs touch) is split between
   its peaks (only blobs elongated or over twice the frame's median area are searched); the parts,
   and unsplit blobs too elongated for one round marker, are flagged ``merged``.

``MarkerDetector.detect`` returns ``Blobs``; ``DetectionTable`` holds them per frame and camera.
A 720 x 1280 frame with 40 markers takes 4-7 ms on one core of a shared (contended) 2-core machine,
against 8.3 ms for real time at 120 fps (``benchmarks/bench_detect.py``).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .files import text_stream, write_csv

__all__ = ["Blobs", "DetectionTable", "MarkerDetector", "iterative_threshold", "median_background"]


def iterative_threshold(hist, below_weight: float = 0.6, tol: float = 0.25, max_iter: int = 100) -> float:
    """Threshold ``T`` of a histogram (bin ``v`` counts pixels of value ``v``):
    ``T = below_weight * mean(values < T) + (1 - below_weight) * mean(values >= T)``, iterated from
    the overall mean. Returns ``inf`` when all values are equal."""
    hist = np.asarray(hist, dtype=np.float64).ravel()
    values = np.arange(hist.size, dtype=np.float64)
    counts = np.cumsum(hist)
    sums = np.cumsum(hist * values)
    total, total_sum = counts[-1], sums[-1]
    if total <= 0:
        return float("inf")
    T = total_sum / total
    for _ in range(max_iter):
        k = int(np.ceil(T)) - 1  # bins 0..k are below T
        k = min(max(k, -1), hist.size - 1)
        n_below = counts[k] if k >= 0 else 0.0
        s_below = sums[k] if k >= 0 else 0.0
        n_above, s_above = total - n_below, total_sum - s_below
        if n_above <= 0 or n_below <= 0:
            return float("inf") if n_above <= 0 else T
        new = below_weight * s_below / n_below + (1 - below_weight) * s_above / n_above
        if abs(new - T) < tol:
            return float(new)
        T = new
    return float(T)


def median_background(frames) -> np.ndarray:
    """Pixel-wise median (uint8) of an iterable of gray frames: moving markers vanish from it."""
    stack = np.stack([np.asarray(f) for f in frames])
    if stack.ndim != 3:
        raise ValueError(f"expected gray (H, W) frames, got a stack of shape {stack.shape}")
    return np.median(stack, axis=0).astype(np.uint8)


@dataclass
class Blobs:
    """Markers found in one image, ``n`` of them: ``xy`` ``(n, 2)`` sub-pixel centroids (OpenCV pixel
    coordinates), ``area`` ``(n,)`` pixels above threshold, ``peak`` ``(n,)`` largest response,
    ``merged`` ``(n,)`` whether the blob was split from touching markers, and the threshold used."""

    xy: np.ndarray
    area: np.ndarray
    peak: np.ndarray
    merged: np.ndarray
    threshold: float = float("nan")

    def __len__(self) -> int:
        return len(self.xy)

    @classmethod
    def empty(cls, threshold: float = float("nan")) -> Blobs:
        return cls(np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool), threshold)


def _gray(image) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[..., 0]
    if image.ndim != 2:
        raise ValueError(f"expected a (H, W) or (H, W, 3) image, got shape {image.shape}")
    return image


class MarkerDetector:
    """Threshold + LoG white-marker detector.

    Args:
        sigma: Gaussian scale (px), about the marker's radius in the image.
        min_area: components with fewer pixels above threshold are dropped.
        max_area: components with more are dropped (glare, lights); ``None`` keeps all.
        background: uint8 ``(H, W)`` background image (``median_background``); ``None``: black.
        below_weight: weight of the mean below T in the iterative threshold (0.6 in the paper).
        min_response: floor on T (response units), so that an empty frame yields no noise blobs.
        split_merged: split components that hold several LoG peaks.
        max_elongation: an unsplit blob longer than this ratio of its axes is flagged ``merged``
            (two markers too close to resolve: its centroid lies between them).
    """

    def __init__(self, sigma: float = 2.0, min_area: int = 3, max_area: int | None = None, background=None,
                 below_weight: float = 0.6, min_response: float = 4.0, split_merged: bool = True,
                 max_elongation: float = 1.5):
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        if min_area < 1 or (max_area is not None and max_area < min_area):
            raise ValueError(f"need 1 <= min_area <= max_area, got {min_area}, {max_area}")
        if not 0 < below_weight < 1:
            raise ValueError(f"below_weight must be in (0, 1), got {below_weight}")
        self.sigma = float(sigma)
        self.min_area = int(min_area)
        self.max_area = max_area
        self.below_weight = float(below_weight)
        self.min_response = float(min_response)
        self.split_merged = bool(split_merged)
        if not max_elongation >= 1:
            raise ValueError(f"max_elongation must be >= 1, got {max_elongation}")
        self.max_elongation = float(max_elongation)
        self._ksize = 2 * int(np.ceil(3 * self.sigma)) + 1
        self._peak_kernel = np.ones((3, 3), np.uint8)
        self.background = None
        self._background_log = None
        self._buffers = None
        if background is not None:
            self.set_background(background)

    def set_background(self, background) -> None:
        background = _gray(background)
        if background.dtype != np.uint8:
            raise TypeError(f"background must be uint8, got {background.dtype}")
        self.background = np.ascontiguousarray(background)
        self._background_log = self._log(background)
        self._buffers = None

    def _log(self, gray, out=None):
        """``-sigma^2 * LoG(gray)`` as float32 (into ``out`` if given)."""
        blurred = cv2.GaussianBlur(gray.astype(np.float32), (self._ksize, self._ksize), self.sigma)
        return cv2.Laplacian(blurred, cv2.CV_32F, dst=out, ksize=1, scale=-self.sigma ** 2)

    def response(self, gray) -> tuple[np.ndarray, np.ndarray]:
        """The uint8 response ``R`` and the background-subtracted image (the centroid weights)."""
        if self.background is not None and self.background.shape != gray.shape:
            raise ValueError(f"frame is {gray.shape[::-1]} (w, h) but the background is "
                             f"{self.background.shape[::-1]}")
        if self._buffers is None or self._buffers[0].shape != gray.shape:
            self._buffers = (np.empty(gray.shape, np.float32), np.empty(gray.shape, np.uint8),
                             np.empty(gray.shape, np.uint8))
        log_buf, resp, diff = self._buffers
        self._log(gray, out=log_buf)
        if self._background_log is not None:
            cv2.subtract(log_buf, self._background_log, dst=log_buf)
            cv2.subtract(gray, self.background, dst=diff)
        else:
            diff[...] = gray
        cv2.threshold(log_buf, 0, 0, cv2.THRESH_TOZERO, dst=log_buf)
        cv2.convertScaleAbs(log_buf, dst=resp)
        return resp, diff

    def threshold(self, response) -> float:
        """The iterative threshold over the pixels with a positive response (every other row and
        column: the statistic does not need all of them)."""
        hist = cv2.calcHist([response[::2, ::2]], [0], None, [256], [0, 256]).ravel()
        hist[0] = 0
        return max(iterative_threshold(hist, self.below_weight), self.min_response)

    def detect(self, image) -> Blobs:
        """Markers in one frame (uint8 gray or BGR)."""
        gray = _gray(image)
        if gray.dtype != np.uint8:
            raise TypeError(f"frames must be uint8, got {gray.dtype}")
        resp, diff = self.response(gray)
        T = self.threshold(resp)
        if not np.isfinite(T):
            return Blobs.empty(T)
        mask = cv2.threshold(resp, int(np.floor(T)), 255, cv2.THRESH_BINARY)[1]
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        components = []
        for contour in contours:
            x0, y0, w, h = cv2.boundingRect(contour)
            if w * h < self.min_area:
                continue
            # this component's pixels: inside its outline and above threshold
            own = np.zeros((h, w), np.uint8)
            cv2.drawContours(own, [contour], 0, 1, thickness=-1, offset=(-x0, -y0))
            own &= mask[y0:y0 + h, x0:x0 + w]
            a = cv2.countNonZero(own)
            if a < self.min_area or (self.max_area is not None and a > self.max_area):
                continue
            patch = diff[y0:y0 + h, x0:x0 + w]
            weights = (patch * own).astype(np.float32)
            m = cv2.moments(weights)
            if m["m00"] > 0:
                components.append((x0, y0, w, h, own, a, patch, weights, m))
        # only blobs that look like more than one marker are searched for several peaks: elongated
        # ones (two markers) and large ones (three or more in a cluster can be round)
        typical_area = float(np.median([c[5] for c in components])) if components else 0.0
        xy, area, peak, merged = [], [], [], []
        for x0, y0, w, h, own, a, patch, weights, m in components:
            r = resp[y0:y0 + h, x0:x0 + w] * own
            elongation = _elongation(m)
            suspect = elongation > self.max_elongation or a > 2 * typical_area
            # the saddle test looks at the whole patch: a large marker's inside is not in the mask
            peaks = self._peaks(r, T, patch) if self.split_merged and suspect and a >= 2 * self.min_area else None
            if peaks is None or len(peaks) < 2:
                xy.append((x0 + m["m10"] / m["m00"], y0 + m["m01"] / m["m00"]))
                area.append(a)
                peak.append(float(r.max()))
                merged.append(elongation > self.max_elongation)
                continue
            # split the component between its peaks (nearest peak wins)
            yy, xx = np.nonzero(own)
            d = (xx[:, None] - peaks[None, :, 0]) ** 2 + (yy[:, None] - peaks[None, :, 1]) ** 2
            owner = np.argmin(d, axis=1)
            wv = weights[yy, xx]
            for j in range(len(peaks)):
                sel = owner == j
                total = wv[sel].sum()
                if total <= 0 or sel.sum() < self.min_area:
                    continue
                xy.append((x0 + (wv[sel] * xx[sel]).sum() / total, y0 + (wv[sel] * yy[sel]).sum() / total))
                area.append(int(sel.sum()))
                peak.append(float(r[yy[sel], xx[sel]].max()))
                merged.append(True)
        if not xy:
            return Blobs.empty(T)
        return Blobs(np.array(xy, dtype=np.float64), np.array(area, np.int64), np.array(peak), np.array(merged), T)

    def _peaks(self, r, T, weights):
        """``(p, 2)`` x, y of the local maxima of ``r`` that stand apart: two maxima belong to one
        marker when the image (``weights``) between them never dips below ``saddle`` of the lower
        end (a marker larger than ``sigma`` has a ring of LoG maxima but a flat inside)."""
        dilated = cv2.dilate(r, self._peak_kernel)
        yy, xx = np.nonzero((r == dilated) & (r > T))
        if len(xx) < 2:
            return None
        order = np.argsort(-r[yy, xx].astype(int), kind="stable")
        kept: list[tuple[int, int]] = []
        for i in order:
            x, y = int(xx[i]), int(yy[i])
            if all((x - px) ** 2 + (y - py) ** 2 > (1.5 * self.sigma) ** 2
                   and _dips_between(weights, (x, y), (px, py)) for px, py in kept):
                kept.append((x, y))
        return np.array(kept, dtype=np.float64)



def _dips_between(image, a, b, saddle: float = 0.8) -> bool:
    """Whether ``image`` falls below ``saddle`` x the lower end on the segment from ``a`` to ``b``."""
    n = int(max(abs(a[0] - b[0]), abs(a[1] - b[1]))) + 1
    xs = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    ys = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    lower = min(float(image[a[1], a[0]]), float(image[b[1], b[0]]))
    return float(image[ys, xs].min()) < saddle * lower


def _elongation(moments: dict) -> float:
    """Ratio of the major to the minor axis of a weighted blob (1 for a round marker)."""
    m00 = moments["m00"]
    a, b, c = moments["mu20"] / m00, moments["mu11"] / m00, moments["mu02"] / m00
    root = np.sqrt(max(((a - c) / 2) ** 2 + b * b, 0.0))
    major, minor = (a + c) / 2 + root, (a + c) / 2 - root
    return float(np.sqrt(major / minor)) if minor > 1e-12 else float("inf")


class DetectionTable:
    """Detections per frame and camera.

    One small array per (frame, camera) cell, so a long session stays compact: 40 bytes a
    detection. The CSV has the columns ``frame`` (session frame index), ``camera`` (name), ``x``,
    ``y`` (px), ``area``, ``peak``, ``merged``."""

    COLUMNS = ("frame", "camera", "x", "y", "area", "peak", "merged")

    def __init__(self, cameras: list[str] | None = None):
        self.cameras = list(cameras or [])
        self._cells: dict[tuple[int, str], np.ndarray] = {}  # (n, 5): x, y, area, peak, merged
        self._count = 0

    def add(self, camera: str, frame: int, blobs: Blobs) -> None:
        """Add one camera's detections in one session frame (again: appended to that cell)."""
        if camera not in self.cameras:
            self.cameras.append(camera)
        if len(blobs):  # like the CSV, the table keeps no empty cells
            cell = np.column_stack([blobs.xy.reshape(-1, 2), blobs.area, blobs.peak, blobs.merged])
            self._put(int(frame), camera, cell.astype(np.float64))

    def _put(self, frame: int, camera: str, cell: np.ndarray) -> None:
        key = (frame, camera)
        old = self._cells.get(key)
        self._cells[key] = cell if old is None else np.concatenate([old, cell])
        self._count += len(cell)

    def __len__(self) -> int:
        return self._count

    @property
    def frames(self) -> list[int]:
        """The session frames with at least one detection, in order."""
        return sorted({frame for frame, _ in self._cells})

    def _cell(self, frame: int, camera: str) -> np.ndarray:
        return self._cells.get((int(frame), camera), np.zeros((0, 5)))

    def points(self, frame: int, camera: str) -> np.ndarray:
        """``(n, 2)`` detections of one camera in one frame."""
        return self._cell(frame, camera)[:, :2].copy()

    def merged(self, frame: int, camera: str) -> np.ndarray:
        """``(n,)`` whether each of those detections came from merged markers."""
        return self._cell(frame, camera)[:, 4].astype(bool)

    def frame(self, frame: int) -> dict[str, np.ndarray]:
        """``{camera: (n, 2)}`` for one frame (every camera, possibly empty)."""
        return {cam: self.points(frame, cam) for cam in self.cameras}

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(self.cameras, 0)
        for (_, camera), cell in self._cells.items():
            out[camera] += len(cell)
        return out

    def _rows(self):
        for (frame, camera), cell in self._cells.items():
            for x, y, area, peak, merged in cell:
                yield [frame, camera, f"{x:.4f}", f"{y:.4f}", int(area), f"{peak:.1f}", int(merged)]

    def save_csv(self, path) -> Path:
        """Write the table atomically."""
        return write_csv(path, list(self.COLUMNS), self._rows())

    @classmethod
    def load_csv(cls, path) -> DetectionTable:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no such file: {path}")
        table = cls()
        cells: dict[tuple[int, str], list[list[float]]] = {}
        with text_stream(path) as stream:
            reader = csv.DictReader(stream)
            missing = set(cls.COLUMNS) - set(reader.fieldnames or [])
            if missing:
                raise ValueError(f"{path}: not a detection table, missing columns {sorted(missing)}")
            for line, row in enumerate(reader, start=2):
                try:
                    values = [float(row["x"]), float(row["y"]), float(row["area"]), float(row["peak"]),
                              float(int(row["merged"]))]
                    key = (int(row["frame"]), row["camera"])
                except (TypeError, ValueError) as error:
                    raise ValueError(f"{path}, line {line}: {error}") from None
                if key[1] not in table.cameras:
                    table.cameras.append(key[1])
                cells.setdefault(key, []).append(values)
        for (frame, camera), values in cells.items():
            table._put(frame, camera, np.asarray(values, dtype=np.float64).reshape(-1, 5))
        return table
