"""Subsampling a stream of timestamps to a target rate (shared by video ingest and converters).

Policy (documented in docs/data.md): for every tick ``k / rate`` (k = 0, 1, ...) between the
first and the last timestamp, keep the frame whose timestamp is nearest to the tick (ties go
to the earlier frame). A frame is kept at most once, so a source slower than the target rate
is not padded with duplicates, and the kept frames keep their *true* timestamps. This works on
variable-frame-rate input because it never counts frames.
"""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction


def as_fraction(x: float | int | str | Fraction) -> Fraction:
    """Exact rational of a rate or time (``'10'``, ``29.97``, ``Fraction(30000, 1001)``)."""
    if isinstance(x, Fraction):
        return x
    if isinstance(x, float):
        return Fraction(x).limit_denominator(1_000_000)
    return Fraction(x)


class TickSelector:
    """Streaming nearest-frame-per-tick selection.

    Feed frames in decoding order with :meth:`push`; it returns the *keys* of frames that are
    selected, in order, as soon as they are known. Times are relative to the first pushed frame
    (the time origin), so the first frame is always kept.

    >>> sel = TickSelector(rate=10)
    >>> kept = []
    >>> for i, t in enumerate([0.0, 0.04, 0.08, 0.12, 0.16, 0.2, 0.24]):
    ...     kept += sel.push(i, t)
    >>> kept + sel.finish()
    [0, 2, 5]
    """

    def __init__(self, rate: float | int | str | Fraction):
        self.rate = as_fraction(rate)
        if self.rate <= 0:
            raise ValueError(f"rate must be positive, got {rate}")
        self._k = 0
        self._prev: tuple[object, Fraction] | None = None
        self._last_key: object = object()
        self.origin: Fraction | None = None

    def _tick(self) -> Fraction:
        return self._k / self.rate

    def _emit(self, key: object, out: list) -> None:
        if key is not self._last_key and key != self._last_key:
            out.append(key)
            self._last_key = key

    def push(self, key: object, time: float | Fraction) -> list:
        """Offer frame ``key`` at absolute ``time``; returns the keys selected by it (0-2).

        Frames whose time does not increase are ignored (broken timestamps)."""
        t = as_fraction(time)
        if self.origin is None:
            self.origin = t
        t = t - self.origin
        if self._prev is not None and t <= self._prev[1]:
            return []
        out: list = []
        while self._tick() <= t:
            tick = self._tick()
            if self._prev is not None and tick - self._prev[1] <= t - tick:
                self._emit(self._prev[0], out)
            else:
                self._emit(key, out)
            self._k += 1
        self._prev = (key, t)
        return out

    def finish(self) -> list:
        """Nothing is pending at the end (ticks after the last frame select nothing): ``[]``."""
        return []


def select_nearest(times: Iterable[float | Fraction], rate: float | int | str | Fraction) -> list[int]:
    """Indices of ``times`` (increasing) kept at ``rate`` by the :class:`TickSelector` policy.

    >>> select_nearest([0.0, 0.05, 0.1, 0.15, 0.2, 0.26], 10)
    [0, 2, 4]
    """
    sel = TickSelector(rate)
    kept: list[int] = []
    for i, t in enumerate(times):
        kept += sel.push(i, t)
    return kept + sel.finish()
