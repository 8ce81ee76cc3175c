"""A robot controller's clock mapped onto the host's (cellcal.timesync.ClockMap).

EGM stamps each message with the controller's u32 millisecond clock (header.tm), RTDE with
seconds since controller start. The host receives each message some time later; the lower
envelope of (host receive time - controller time) gives the offset without the network's
delay, and its slope the drift. The mapped time is when the controller measured the pose.
"""

from __future__ import annotations

import time

from cellcal.timesync import ClockMap, unwrap_counter

__all__ = ["ControllerClock"]


class ControllerClock:
    """Feed every (controller seconds, host monotonic seconds) pair to :meth:`update`; it returns
    the controller time mapped onto the host wall clock, s. ``wrap_ms_bits``: the controller
    clock is a wrapping millisecond counter of that width (EGM: 32), None for a float clock that
    does not wrap (RTDE)."""

    def __init__(self, wrap_ms_bits: int | None = None, bin_s: float = 0.5):
        self._map = ClockMap(bin_s=bin_s, bits=64)
        self._wrap_bits = wrap_ms_bits
        self._ms: int | None = None
        self._wall_minus_mono = time.time() - time.monotonic()

    def _device_us(self, controller: float, advance: bool = True) -> int:
        """The stamp in us, a wrapping one unwrapped nearest the latest (which ``advance`` moves on)."""
        if self._wrap_bits is None:
            return int(round(float(controller) * 1e6))
        raw = int(controller)
        ms = raw if self._ms is None else unwrap_counter(self._ms, raw, self._wrap_bits)
        if advance:
            self._ms = ms
        return ms * 1000

    def update(self, controller: float, host_mono_s: float) -> float:
        """Add one message: its controller stamp (ms counter value for a wrapping clock, else
        seconds) received at ``host_mono_s`` (time.monotonic()); the mapped host wall time, s."""
        us = self._device_us(controller)
        self._map.update(us, host_mono_s)
        return self._map.to_host(us) + self._wall_minus_mono

    def to_host(self, controller: float) -> float:
        """A controller stamp (as for :meth:`update`) mapped onto the host wall clock with the map
        as it stands, s, without adding a sample: for stamps received earlier, once later
        samples have lowered the envelope."""
        us = self._device_us(controller, advance=False)
        return self._map.to_host(us) + self._wall_minus_mono

    @property
    def ready(self) -> bool:
        """True once offset and drift are fitted (a few seconds of stream)."""
        return self._map.ready
