"""Per-pair stereo audio windows of a fixed length L (the audio label of docs/layout.md).

The window of pair (i, j) is samples ``[round(t_i * 44100), round(t_j * 44100))`` of the
sequence's ``audio.wav`` (docs/layout.md, "Audio of a frame pair"). Parts of the window before
the first or after the last sample of the file are zero-padded. The window is then brought to
exactly ``L`` samples:

- lengths within 10 % of ``L`` (frame-timing jitter, e.g. 4410 vs 4411 at 10 fps) are linearly
  interpolated onto ``L`` evenly spaced instants spanning the window;
- larger ratios (a stride > 1, another frame rate) are first resampled with a polyphase
  anti-aliasing filter (:func:`scipy.signal.resample_poly`, rational ratio with denominator
  <= 64), then interpolated onto exactly ``L``.

So the label always covers the real time between the two frames.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..layout import AUDIO_RATE, pcm_to_float

DEFAULT_AUDIO_LEN = AUDIO_RATE // 10  # 0.1 s: one pair at 10 fps


def fit_length(x: np.ndarray, length: int) -> np.ndarray:
    """Resample audio (n, C) to (length, C) float32 as described in the module docstring.

    >>> fit_length(np.ones((4411, 2), np.float32), 4410).shape
    (4410, 2)
    """
    x = np.asarray(x, dtype=np.float32)
    n = x.shape[0]
    if n == length:
        return x
    if n == 0:
        return np.zeros((length, x.shape[1]), np.float32)
    ratio = length / n
    if not 0.9 <= ratio <= 1.1 and n > 1:
        from scipy.signal import resample_poly

        fr = Fraction(length, n).limit_denominator(64)
        x = resample_poly(x, fr.numerator, fr.denominator, axis=0, padtype="line").astype(np.float32)
        n = x.shape[0]
        if n == length:
            return x
    # sample centres of the output, in input-sample units
    pos = (np.arange(length, dtype=np.float64) + 0.5) * (n / length) - 0.5
    base = np.arange(n, dtype=np.float64)
    return np.stack([np.interp(pos, base, x[:, c]) for c in range(x.shape[1])], 1).astype(np.float32)


class AudioTrack:
    """Lazy, memory-mapped reader of one ``audio.wav`` (stereo 16-bit PCM, any rate).

    The mapping is opened on first use in each process and dropped when pickled, so a dataset
    holding tracks can be sent to DataLoader workers cheaply."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._data: np.ndarray | None = None
        self._rate: int | None = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "_data": None, "_rate": None}

    def _open(self) -> None:
        from scipy.io import wavfile

        try:
            rate, data = wavfile.read(self.path, mmap=True)
        except (ValueError, OSError) as e:
            raise InputError(f"unreadable WAV file ({e})", self.path) from None
        if data.ndim == 1:
            data = data[:, None]
        if data.shape[1] not in (1, 2):
            raise InputError(f"expected mono or stereo audio, found {data.shape[1]} channels", self.path)
        self._data, self._rate = data, int(rate)

    @property
    def rate(self) -> int:
        if self._rate is None:
            self._open()
        return self._rate  # type: ignore[return-value]

    @property
    def num_samples(self) -> int:
        if self._data is None:
            self._open()
        return int(self._data.shape[0])  # type: ignore[union-attr]

    def samples(self, start: int, stop: int) -> np.ndarray:
        """Samples [start, stop) as float32 (stop - start, 2) in [-1, 1], zero outside the file."""
        if self._data is None:
            self._open()
        data = self._data
        out = np.zeros((max(0, stop - start), 2), np.float32)
        a, b = max(start, 0), min(stop, data.shape[0])
        if b > a:
            chunk = pcm_to_float(np.asarray(data[a:b]))
            out[a - start : b - start] = chunk if chunk.shape[1] == 2 else np.repeat(chunk, 2, 1)
        return out

    def window(self, t0: float, t1: float, length: int) -> tuple[np.ndarray, bool]:
        """The audio between times t0 and t1 (s) as (2, length) float32, and whether any of the
        window lies inside the file (False: all zeros, no label). A file at another rate than
        44.1 kHz still gives ``length`` samples spanning the same interval."""
        rate = self.rate
        start, stop = int(round(t0 * rate)), int(round(t1 * rate))
        inside = stop > 0 and start < self.num_samples and stop > start
        if not inside:
            return np.zeros((2, length), np.float32), False
        return np.ascontiguousarray(fit_length(self.samples(start, stop), length).T), True
