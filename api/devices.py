"""The cell's devices as the service holds them: one robot driver and one scanner driver, built
from the settings, connected when first needed and again after a lost link.

``Devices.robot()`` / ``Devices.scanner()`` hand the runner connected drivers (the scanner
streaming) or raise DriverError saying what failed; ``status()`` reports both without raising,
for /v1/devices and the readiness check. Drivers are built lazily so the service starts (and
serves stored data) with the cell switched off.

A scanner counts as connected only when it is: its driver's state is connected or streaming
(not recovering a lost link), and, while streaming, a scan arrived within ``scanner_stall_s``
(judged from the driver's ``scans_received`` across status readings, so a reading never takes
scans from the runner). Its detail says the link state, scans received, dropped as unstamped
(by reason), dropped by a full buffer, link drops and reconnects.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from drivers import open_robot, open_scanner
from drivers.errors import DriverConnectionError, DriverError

from .settings import limits_from_settings

__all__ = ["Devices", "DeviceStatus"]


@dataclass(frozen=True)
class DeviceStatus:
    """What /v1/devices says of one device."""

    configured: bool
    connected: bool = False
    kind: str | None = None
    address: str | None = None
    armed: bool | None = None
    moving: bool | None = None
    fault: str | None = None
    mode: str | None = None
    error: str | None = None
    detail: dict | None = None


#: The scanner kind the config describes ([scanner]: address and port of a SICK LMS4000).
SCANNER_KIND = "sick-lms4000"

#: [robot] settings -> the keyword options of that kind's driver (drivers/registry.py).
_ROBOT_OPTIONS = {
    "abb": lambda r: dict(rws_port=r.port or (443 if r.rws_version == 2 else 80), rws_version=r.rws_version,
                          username=r.username, password=r.password, tool=r.tool, wobj=r.work_object,
                          egm_port=r.egm_port),
    "ur": lambda r: dict(tcp_offset_T=None if r.tcp_offset is None else r.tcp_offset.T()),
}


def _build_robot(settings):
    r = settings.robot
    options = _ROBOT_OPTIONS.get(r.kind, lambda r: {})(r)
    return open_robot(r.kind, r.address, limits_from_settings(settings), **options)


def _build_scanner(settings):
    s = settings.scanner
    return open_scanner(SCANNER_KIND, s.address, port=s.port)


class Devices:
    """The robot and scanner of the configured cell, opened by kind through drivers.open_robot /
    open_scanner (drivers/registry.py). ``robot_factory`` / ``scanner_factory`` (settings ->
    driver) replace the built-in ones (tests)."""

    def __init__(self, settings, *, robot_factory=_build_robot, scanner_factory=_build_scanner):
        self.settings = settings
        self._robot_factory = robot_factory
        self._scanner_factory = scanner_factory
        self._robot = None
        self._scanner = None
        self._lock = threading.RLock()
        self.last_error: dict[str, str] = {}
        self.status_ttl_s = 0.25
        #: a streaming scanner whose scans_received has not grown for this long is shown stalled
        self.scanner_stall_s = 1.0
        self._status = None
        self._status_lock = threading.Lock()
        self._scan_count: tuple[object, int, float] | None = None  # (driver, scans_received, when it last grew)

    def robot(self):
        """The connected robot driver; connects (again) if needed. DriverError if it cannot."""
        if self.settings.robot is None:
            raise DriverError("no robot is configured ([robot] in the config file)")
        with self._lock:
            if self._robot is None:
                self._robot = self._robot_factory(self.settings)
            try:
                if not self._robot.state().connected:
                    self._robot.connect()
            except DriverError as e:
                self.last_error["robot"] = f"{type(e).__name__}: {e}"
                raise
            self.last_error.pop("robot", None)
            return self._robot

    def scanner(self):
        """The connected, streaming scanner driver. DriverError if it cannot be reached."""
        if self.settings.scanner is None:
            raise DriverError("no scanner is configured ([scanner] in the config file)")
        from drivers.base import ScannerState

        with self._lock:
            if self._scanner is None:
                self._scanner = self._scanner_factory(self.settings)
            try:
                if self._scanner.state == ScannerState.RECOVERING:
                    raise DriverConnectionError("the scanner's link is being recovered by its driver")
                if self._scanner.state == ScannerState.DISCONNECTED:
                    self._scanner.connect()
                if self._scanner.state != ScannerState.STREAMING:
                    self._scanner.start()
            except DriverError as e:
                self.last_error["scanner"] = f"{type(e).__name__}: {e}"
                raise
            self.last_error.pop("scanner", None)
            return self._scanner

    def cached_status(self) -> dict[str, DeviceStatus] | None:
        """The last status if younger than ``status_ttl_s``, else None (no device is asked)."""
        with self._status_lock:
            if self._status is not None and time.monotonic() - self._status[0] < self.status_ttl_s:
                return self._status[1]
        return None

    def status(self, connect: bool = False) -> dict[str, DeviceStatus]:
        """Both devices' status; ``connect`` tries to connect first. Never raises. Answers from
        the last reading when it is younger than ``status_ttl_s``: dashboards poll this, and
        each reading is a round trip to the controller."""
        now = time.monotonic()
        with self._status_lock:
            if not connect and self._status is not None and now - self._status[0] < self.status_ttl_s:
                return self._status[1]
        out = {"robot": self._robot_status(connect), "scanner": self._scanner_status(connect)}
        with self._status_lock:
            self._status = (time.monotonic(), out)
        return out

    def _robot_status(self, connect: bool) -> DeviceStatus:
        r = self.settings.robot
        if r is None:
            return DeviceStatus(False)
        try:
            robot = self.robot() if connect else self._robot
            if robot is None:
                return DeviceStatus(True, False, r.kind, r.address, error=self.last_error.get("robot"))
            st = robot.state()
            return DeviceStatus(True, st.connected, r.kind, r.address, st.armed, st.moving, st.fault, st.mode)
        except DriverError as e:
            return DeviceStatus(True, False, r.kind, r.address, error=f"{type(e).__name__}: {e}")

    def _scanner_status(self, connect: bool) -> DeviceStatus:
        s = self.settings.scanner
        if s is None:
            return DeviceStatus(False)
        from drivers.base import ScannerState

        address = f"{s.address}:{s.port}"
        try:
            sc = self.scanner() if connect else self._scanner
        except DriverError as e:
            sc, error = self._scanner, f"{type(e).__name__}: {e}"
        else:
            error = None
        if sc is None:
            return DeviceStatus(True, False, SCANNER_KIND, address, error=error or self.last_error.get("scanner"))
        state = sc.state
        detail = {"state": state.value, **self._scanner_counts(sc)}
        try:
            if state != ScannerState.DISCONNECTED:
                info = sc.info()
                detail.update(firmware=info.firmware, identity=info.identity, serial=info.serial)
        except DriverError as e:
            error = error or f"{type(e).__name__}: {e}"
        connected = state in (ScannerState.CONNECTED, ScannerState.STREAMING) and error is None
        if state == ScannerState.RECOVERING:
            error = error or "the link is lost; the driver is connecting again"
        elif state == ScannerState.STREAMING:
            quiet = self._quiet_s(sc, detail.get("scans_received"))
            detail["quiet_s"] = None if quiet is None else round(quiet, 3)
            if quiet is not None and quiet > self.scanner_stall_s:
                connected = False
                error = error or f"no scan for {quiet:.1f} s while streaming (stalled)"
        elif state == ScannerState.DISCONNECTED:
            error = error or self.last_error.get("scanner")
        return DeviceStatus(True, connected, SCANNER_KIND, address, error=error, detail=detail)

    @staticmethod
    def _scanner_counts(sc) -> dict:
        """The driver's monitoring figures that it has (received, unstamped, dropped, link drops)."""
        out = {}
        for key, attr in (("scans_received", "scans_received"), ("scans_unstamped", "scans_unstamped"),
                          ("unstamped_reasons", "unstamped_reasons"), ("scans_dropped_buffer_full", "dropped_total"),
                          ("link_drops", "link_drops"), ("reconnects", "reconnects")):
            v = getattr(sc, attr, None)
            if v is not None:
                out[key] = dict(v) if isinstance(v, dict) else int(v)
        return out

    def _quiet_s(self, sc, received: int | None) -> float | None:
        """Seconds since the scanner's ``scans_received`` last grew, as seen by status readings
        (None: unknown, at the first reading or without the count)."""
        if received is None:
            return None
        now = time.monotonic()
        with self._status_lock:
            last = self._scan_count
            if last is None or last[0] is not sc or received != last[1]:
                self._scan_count = (sc, received, now)
                return None if last is None or last[0] is not sc else 0.0
            return now - last[2]

    def close(self) -> None:
        with self._lock:
            for dev in (self._robot, self._scanner):
                if dev is not None:
                    try:
                        dev.close()
                    except DriverError:
                        pass
            self._robot = None
            self._scanner = None

