"""Exposure brackets -> one linear HDR image (Debevec & Malik, SIGGRAPH 1997).

Every bracket ``k`` of a shot is decoded to linear values ``L_k`` (OCIO from the manifest's
colour space, or a response curve recovered from the brackets), divided by its exposure
``e_k`` and averaged with per-channel weights ``w(z)`` of the *stored* code values ``z``::

    E = sum_k w(z_k) L_k / e_k  /  sum_k w(z_k)                      (Debevec & Malik eq. 6)

``w`` is the Debevec hat: zero at and below ``low`` (near-black: quantisation and noise
dominate), rising to 1 at mid-range, falling to zero at the clip level. A bracket in which any
channel of a pixel is clipped gets weight 0 for the whole pixel, because a colour conversion
that mixes channels (e.g. to ACEScg) would carry the clipped channel's error into the others.

Unknown response (``color_space: "unknown"``): :func:`recover_response` solves the Debevec-Malik
least squares for the log inverse response ``g(z) = ln(E e)`` on sampled pixels, with a second-
difference smoothness term. The gauge is fixed by ``g(mid) = 0`` per channel, so the merged
radiance of an unknown response is relative (mid-grey code at exposure 1 -> 1.0): a grey-card
calibration (``lights`` stage) absorbs the scale.

All functions stream one bracket at a time (accumulators), so memory stays at a few full-size
float images whatever the number of brackets.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import imageio


class HdrError(ValueError):
    """Brackets that cannot be merged (size mismatch, no exposure, bad response)."""


# --------------------------------------------------------------------------- weighting
def hat_weight(codes: np.ndarray, low: float, high: float) -> np.ndarray:
    """Debevec-Malik hat weight of stored code values.

    Parameters
    ----------
    codes : (...,) float, code values in file units (0..1 for integer files).
    low : codes at or below it get weight 0 (near-black).
    high : codes at or above it get weight 0 (clip level); ``inf`` means no clip level, in
        which case every code above ``low`` has weight 1 (float files: no quantisation trend).

    Returns
    -------
    (...,) float32 in [0, 1], peaking at ``(low + high) / 2``.
    """
    codes = np.asarray(codes, dtype=np.float32)
    if not np.isfinite(high):
        return (codes > low).astype(np.float32)
    half = 0.5 * (high - low)
    w = np.clip(1.0 - np.abs(codes - (low + half)) / half, 0.0, 1.0)
    w[(codes <= low) | (codes >= high)] = 0.0  # exactly zero, whatever the rounding
    return w.astype(np.float32)


# --------------------------------------------------------------------------- response curves
@dataclass(frozen=True)
class Response:
    """A recovered camera response: log inverse response per channel.

    Attributes
    ----------
    log_inverse : (levels, 3) float64, ``g(z) = ln(radiance * exposure)`` at code level
        ``z / (levels - 1)`` in file units (Debevec-Malik ``g``).
    """

    log_inverse: np.ndarray

    @property
    def levels(self) -> int:
        return self.log_inverse.shape[0]

    def linearise(self, codes: np.ndarray) -> np.ndarray:
        """Codes ``(h, w, 3)`` in file units -> linear values ``(h, w, 3)`` float32 (exposure 1)."""
        grid = np.linspace(0.0, 1.0, self.levels)
        out = np.empty(codes.shape, dtype=np.float32)
        for c in range(3):
            out[..., c] = np.exp(np.interp(codes[..., c], grid, self.log_inverse[:, c]))
        return out


def _code_levels(codes: np.ndarray, levels: int) -> np.ndarray:
    """File-unit codes -> integer levels ``0..levels-1`` (nearest)."""
    return np.clip(np.rint(np.asarray(codes) * (levels - 1)), 0, levels - 1).astype(np.int64)


def sample_pixels(stack: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Pick pixels for response recovery, spread over the brightness range.

    Random pixels would mostly sample the common mid-tones; Debevec & Malik ask for samples
    covering the whole range. Pixels are stratified by their mean code over the brackets.

    Parameters
    ----------
    stack : (k, h, w, 3) float, codes of the k brackets of one shot, file units.
    count : number of pixels wanted.

    Returns
    -------
    (m, ) int64 flat pixel indices, ``m <= count``.
    """
    mean = stack.mean(axis=(0, 3)).ravel()
    order = np.argsort(mean, kind="stable")
    strata = np.array_split(order, max(count, 1))
    picks = [s[rng.integers(len(s))] for s in strata if len(s)]
    return np.unique(np.asarray(picks, dtype=np.int64))


def recover_response(samples: list[tuple[np.ndarray, np.ndarray]], levels: int = 256,
                     smoothness: float = 20.0, low: float = 0.0, high: float = 1.0) -> Response:
    """Debevec-Malik least squares for the log inverse response (their ``gsolve``), per channel.

    Minimises ``sum_ij [w(z_ij) (g(z_ij) - ln E_i - ln e_j)]^2 + smoothness^2 sum_z
    [w(z) g''(z)]^2`` with ``g(mid) = 0``; ``E_i`` are the sampled pixels' unknown radiances.

    Parameters
    ----------
    samples : list of ``(codes (k, m, 3) float file units, exposures (k,))``, one per shot:
        m sampled pixels seen in k brackets.
    levels : code levels of the curve (256 for 8-bit files; 16-bit files are binned to it).
    smoothness : lambda of the second-difference term, in units of the data term.
    low, high : hat-weight range in file units.

    Returns
    -------
    Response, made monotone (non-decreasing) after the solve.

    Raises
    ------
    HdrError when fewer than two distinct exposures are given (the response is unobservable).
    """
    exposures = np.concatenate([np.asarray(e, dtype=np.float64) for _, e in samples])
    if len(np.unique(np.round(np.log2(exposures), 6))) < 2:
        raise HdrError("response recovery needs brackets with at least two different exposures")
    grid = np.linspace(0.0, 1.0, levels)
    # Data weights: the hat (clipped and black codes carry no information). Smoothness weights:
    # the same hat floored, so the curve's ends stay defined by extrapolation.
    data_w = hat_weight(grid, low, high)
    smooth_w = np.maximum(data_w, 1.0 / levels)
    curves = np.empty((levels, 3))
    for c in range(3):
        curves[:, c] = _gsolve_channel(samples, c, levels, data_w, smooth_w, smoothness)
    return Response(np.maximum.accumulate(curves, axis=0))


def _gsolve_channel(samples, channel: int, levels: int, data_w: np.ndarray, smooth_w: np.ndarray,
                    smoothness: float) -> np.ndarray:
    """One channel of :func:`recover_response`: sparse least squares (levels + pixels unknowns)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import lsqr

    pixels = sum(codes.shape[1] for codes, _ in samples)
    rows, cols, vals, rhs = [], [], [], []
    row, first_pixel = 0, levels
    for codes, exposures in samples:
        k, m = codes.shape[:2]
        z = _code_levels(codes[..., channel], levels)  # (k, m)
        w = data_w[z]
        for j in range(k):
            r = row + np.arange(m)
            rows += [r, r]
            cols += [z[j], first_pixel + np.arange(m)]
            vals += [w[j], -w[j]]
            rhs.append(w[j] * np.log(exposures[j]))
            row += m
        first_pixel += m
    # Gauge: g(mid) = 0.
    rows.append(np.array([row])); cols.append(np.array([levels // 2])); vals.append(np.array([1.0]))
    rhs.append(np.array([0.0])); row += 1
    # Smoothness: w(z) (g(z-1) - 2 g(z) + g(z+1)).
    z = np.arange(1, levels - 1)
    r = row + np.arange(len(z))
    for offset, coefficient in ((-1, 1.0), (0, -2.0), (1, 1.0)):
        rows.append(r); cols.append(z + offset); vals.append(smoothness * coefficient * smooth_w[z])
    rhs.append(np.zeros(len(z))); row += len(z)
    matrix = coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(row, levels + pixels)).tocsr()
    solution = lsqr(matrix, np.concatenate(rhs), atol=1e-12, btol=1e-12, iter_lim=20000)[0]
    return solution[:levels]


# --------------------------------------------------------------------------- merging
@dataclass
class MergeResult:
    """A merged HDR image.

    Attributes
    ----------
    radiance : (h, w, 3) float32, linear, exposure 1, in the working space.
    clipped : (h, w) bool, clipped in every bracket (radiance is then the lower bound of the
        shortest exposure).
    underexposed : (h, w) bool, no bracket above the near-black level (radiance from the
        longest exposure: noisy).
    """

    radiance: np.ndarray
    clipped: np.ndarray
    underexposed: np.ndarray


@dataclass
class BracketAccumulator:
    """Streaming Debevec-Malik merge: ``add`` brackets one by one, then ``result``.

    Parameters
    ----------
    low : near-black code level (file units) below which a code gets no weight.
    """

    low: float = 0.02
    _numerator: np.ndarray | None = None
    _denominator: np.ndarray | None = None
    _shortest: tuple = field(default=(np.inf, None))
    _longest: tuple = field(default=(0.0, None))
    _clipped_all: np.ndarray | None = None
    _dark_all: np.ndarray | None = None

    def add(self, linear: np.ndarray, codes: np.ndarray, exposure: float, clip_level: float,
            clipped: np.ndarray | None = None) -> None:
        """Add one bracket.

        Parameters
        ----------
        linear : (h, w, 3) float32, decoded linear values (not yet divided by the exposure).
        codes : (h, w, 3) float32, the stored code values (file units) the weights come from.
        exposure : the bracket's exposure (pixel = exposure * radiance).
        clip_level : code level at or above which a channel is clipped (inf for none).
        clipped : optional (h, w) bool, pixels to treat as clipped regardless of the codes.
        """
        if exposure <= 0:
            raise HdrError(f"exposure must be positive, got {exposure}")
        if self._numerator is not None and linear.shape != self._numerator.shape:
            raise HdrError(f"bracket size {linear.shape[:2]} differs from the first bracket's {self._numerator.shape[:2]}")
        pixel_clipped = (codes >= clip_level).any(axis=2) | ~np.isfinite(codes).all(axis=2)
        if clipped is not None:
            pixel_clipped |= clipped
        weight = hat_weight(codes, self.low, clip_level)
        weight[pixel_clipped] = 0.0
        scaled = np.where(np.isfinite(linear), linear, 0.0).astype(np.float32) / np.float32(exposure)
        dark = (codes <= self.low).all(axis=2)
        if self._numerator is None:
            self._numerator = np.zeros_like(scaled)
            self._denominator = np.zeros_like(scaled)
            self._clipped_all = np.ones(pixel_clipped.shape, dtype=bool)
            self._dark_all = np.ones(pixel_clipped.shape, dtype=bool)
        self._numerator += weight * scaled
        self._denominator += weight
        self._clipped_all &= pixel_clipped
        self._dark_all &= dark
        # Fallbacks for pixels no bracket exposes well: the shortest exposure bounds a clipped
        # pixel from below, the longest is the least noisy estimate of a dark one.
        if exposure < self._shortest[0]:
            self._shortest = (exposure, scaled)
        if exposure > self._longest[0]:
            self._longest = (exposure, scaled)

    def result(self) -> MergeResult:
        """The merged image (raises HdrError when nothing was added)."""
        if self._numerator is None:
            raise HdrError("no brackets to merge")
        with np.errstate(invalid="ignore", divide="ignore"):
            merged = self._numerator / self._denominator
        none = self._denominator <= 0
        fallback = np.where(self._clipped_all[..., None], self._shortest[1], self._longest[1])
        merged = np.where(none, fallback, merged).astype(np.float32)
        underexposed = self._dark_all & ~self._clipped_all
        return MergeResult(merged, self._clipped_all.copy(), underexposed)


def decode_bracket(path: Path, colour_space: str, saturation: float | None, working_space: str,
                   response: Response | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Read one bracket: linear values, stored codes and the clip level.

    Parameters
    ----------
    path : the bracket's image file.
    colour_space : OCIO name of the stored values (ignored when ``response`` is given).
    saturation : the manifest's clip level in file units, or None.
    response : a recovered response to linearise with instead of OCIO.

    Returns
    -------
    linear : (h, w, 3) float32 in ``working_space`` (exposure not divided out).
    codes : (h, w, 3) float32, stored values in file units.
    clip_level : float, file-unit clip level (inf for float files without ``saturation``).
    """
    codes, info = imageio.read_raw(path)
    level = imageio.saturation_level(info, saturation)
    if response is not None:
        linear = response.linearise(codes)
    else:
        linear = imageio.convert_colour(codes, colour_space, working_space)
    return linear, codes, level


def merge_files(brackets, colour_space: str, saturation: float | None, working_space: str,
                low: float = 0.02, response: Response | None = None) -> MergeResult:
    """Merge bracket files.

    Parameters
    ----------
    brackets : iterable of objects with ``image`` (path) and ``exposure`` (manifest Brackets).

    Raises
    ------
    HdrError naming the file whose size differs from the first bracket's.
    """
    accumulator = BracketAccumulator(low=low)
    for bracket in brackets:
        linear, codes, level = decode_bracket(bracket.image, colour_space, saturation, working_space, response)
        try:
            accumulator.add(linear, codes, bracket.exposure, level)
        except HdrError as error:
            raise HdrError(f"{bracket.image}: {error}") from None
    return accumulator.result()


def response_samples_from_files(brackets, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Sampled codes of one bracketed shot for :func:`recover_response`.

    Returns
    -------
    codes : (k, m, 3) float32, file units.
    exposures : (k,) float64.
    """
    stack = np.stack([imageio.read_raw(b.image)[0] for b in brackets])
    picks = sample_pixels(stack, count, rng)
    flat = stack.reshape(stack.shape[0], -1, 3)
    return flat[:, picks], np.array([b.exposure for b in brackets], dtype=np.float64)


def dynamic_range_stops(radiance: np.ndarray, valid: np.ndarray) -> float:
    """log2 ratio of the 99.5th to the 0.5th percentile of positive luminance on ``valid`` pixels."""
    luminance = radiance[valid].mean(axis=1)
    luminance = luminance[luminance > 0]
    if luminance.size < 2:
        return 0.0
    lo, hi = np.percentile(luminance, [0.5, 99.5])
    return float(np.log2(hi / lo)) if lo > 0 else 0.0
