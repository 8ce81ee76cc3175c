"""The service as a PLC sees it over Modbus (api.modbus.CellControl): status in registers,
commands by code. The same operations as the REST routes, through the same functions, so a
PLC can do nothing REST could not (activation stays a separate, keyed step)."""

from __future__ import annotations

import math
import threading

import numpy as np

from cellcal.errors import CalibrationError
from drivers.errors import DriverError

from .errors import ApiError
from .modbus import CampaignCode, CellCommandError, CellStatus, ResultCode, ServiceState
from .runner import CampaignState, RunnerBusy

__all__ = ["ServiceControl"]

_CAMPAIGN = {
    CampaignState.RUNNING: CampaignCode.RUNNING, CampaignState.PAUSED: CampaignCode.PAUSED,
    CampaignState.DONE: CampaignCode.DONE, CampaignState.FAILED: CampaignCode.FAILED,
    CampaignState.ABORTED: CampaignCode.ABORTED, CampaignState.INTERRUPTED: CampaignCode.ABORTED,
}


def _number(record_id: str | None, store) -> int:
    """A u32 number for a calibration id: its 1-based position in the store's history."""
    if record_id is None:
        return 0
    ids = [c.id for c in reversed(store.calibrations())]
    return ids.index(record_id) + 1 if record_id in ids else 0


class ServiceControl:
    """CellControl on a running app (api.app.create_app): its store, runner and devices."""

    def __init__(self, app):
        self.app = app
        self._lock = threading.Lock()
        self._last_error = ResultCode.OK
        self._last_campaign: str | None = None
        self._last_result: str | None = None

    @property
    def _state(self):
        return self.app.state

    # --- status ------------------------------------------------------------------------------

    def status(self) -> CellStatus:
        st = self._state
        store, settings, runner = st.store, st.settings, st.runner
        service = self._service_state()
        job = runner.job
        campaign_state, taken, planned, pct = CampaignCode.IDLE, 0, 0, 0.0
        if job is not None:
            campaign_state = _CAMPAIGN.get(job.state, CampaignCode.IDLE)
            taken, planned = job.accepted, len(job.targets)
            pct = 100.0 * (job.accepted + job.rejected) / planned if planned else 0.0
        active = store.active(settings.service.cell)
        T = sd_r = sd_t = None
        if active is not None:
            T = active.T_tool_lidar
            u = (active.result or {}).get("uncertainty") or {}
            sd_r = max(u.get("sd_rot_deg") or [math.nan])
            sd_t = max(u.get("sd_trans_mm") or [math.nan])
        drift_r = drift_t = math.nan
        if self._last_result is not None:
            d = store.calibration(self._last_result).drift or {}
            drift_r, drift_t = d.get("rot_deg", math.nan), d.get("trans_mm", math.nan)
        return CellStatus(
            service_state=service, campaign_state=campaign_state, samples_taken=taken, samples_planned=planned,
            progress_pct=pct, last_error=self._last_error, active_number=_number(active.id if active else None, store),
            T_tool_lidar=None if T is None else np.asarray(T), sd_rot_deg=math.nan if sd_r is None else float(sd_r),
            sd_trans_mm=math.nan if sd_t is None else float(sd_t), drift_rot_deg=float(drift_r),
            drift_trans_mm=float(drift_t), last_result_number=_number(self._last_result, store),
        )

    def _service_state(self) -> ServiceState:
        st = self._state
        if st.settings.robot is None or st.settings.scanner is None:
            return ServiceState.NOT_CONFIGURED
        robot = st.devices.status().get("robot")
        if robot is None or not robot.connected:
            return ServiceState.DISCONNECTED
        if robot.fault:
            return ServiceState.FAULT
        return ServiceState.ARMED if robot.armed else ServiceState.CONNECTED

    # --- commands ----------------------------------------------------------------------------

    def _fail(self, code: ResultCode, message: str):
        self._last_error = code
        raise CellCommandError(code, message)

    def _run(self, fn):
        try:
            out = fn()
            self._last_error = ResultCode.OK
            return out
        except CellCommandError:
            raise
        except RunnerBusy as e:
            self._fail(ResultCode.CAMPAIGN_RUNNING if "one campaign" in str(e) else ResultCode.NO_CAMPAIGN, str(e))
        except DriverError as e:
            self._fail(ResultCode.DEVICE_ERROR, f"{type(e).__name__}: {e}")
        except CalibrationError as e:
            self._fail(ResultCode.CALIBRATION_FAILED, str(e))
        except ApiError as e:
            code = ResultCode.NOT_ARMED if e.kind == "not_armed" else (
                ResultCode.CAMPAIGN_RUNNING if e.status_code == 409 else ResultCode.WRONG_STATE)
            self._fail(code, e.detail)

    def start_campaign(self) -> None:
        """Start a campaign on the newest stored plan (generated if there is none)."""
        from .routes.acquisition import start_run

        def go():
            st = self._state
            plans = st.store.plans()
            if plans:
                plan_id = plans[0].id
            else:
                from cellcal.plan import generate_plan

                from .planning import plan_request, settings_problems

                problems = settings_problems(st.settings)
                if problems:
                    self._fail(ResultCode.NO_PLAN, "; ".join(problems))
                plan = generate_plan(plan_request(st.settings))
                plan_id = st.store.add_plan(plan.to_json(), "generated", len(plan.targets)).id
            self._last_campaign = start_run(self.app, plan_id, "modbus")

        with self._lock:
            self._run(go)

    def pause(self) -> None:
        self._run(self._state.runner.pause)

    def resume(self) -> None:
        self._run(self._state.runner.resume)

    def abort(self) -> None:
        self._run(self._state.runner.abort)

    def calibrate_last(self) -> None:
        """Calibrate the newest campaign that is done."""
        from .routes.calibrations import calibrate_campaign
        from .routes.campaigns import STATUS_COMPLETE

        def go():
            st = self._state
            done = [c for c in st.store.campaigns() if c.status in (CampaignState.DONE, STATUS_COMPLETE)]
            if not done:
                self._fail(ResultCode.NO_CAMPAIGN, "no finished campaign to calibrate")
            cal, _ = calibrate_campaign(st.store, st.settings, done[0].id)
            self._last_result = cal.id
            if not cal.trusted:
                self._fail(ResultCode.UNTRUSTED_RESULT, cal.untrusted_reason or "untrusted result")

        with self._lock:
            self._run(go)

    def activate_last(self) -> None:
        """Activate the last result calibrated over Modbus (the server has checked the key)."""

        def go():
            st = self._state
            if self._last_result is None:
                self._fail(ResultCode.NO_RESULT, "no result calibrated over Modbus since the service started")
            cal = st.store.calibration(self._last_result)
            if not cal.trusted:
                self._fail(ResultCode.UNTRUSTED_RESULT, f"calibration {cal.id} is untrusted and cannot be activated")
            st.store.activate(st.settings.service.cell, cal.id, "modbus")

        with self._lock:
            self._run(go)
