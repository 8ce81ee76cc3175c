"""End-to-end fixtures: the service, its drivers and the fakes as separate processes on loopback.

``sim_cell`` starts the fake scanner and a fake controller (api.simcell, each its own process);
``service`` starts ``cellcal serve`` as its own process on a config describing that cell, and
can kill it (SIGKILL, as a power cut would) and start it again on the same data directory.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from api.security import hash_key
from api.simcell import SimCellProcesses

from waiting import wait_until

KEY = "e2e-admin-key"
HEADERS = {"X-API-Key": KEY}


def toml(obj: dict, prefix: str = "") -> str:
    """A TOML document for a dict of tables, strings, numbers, booleans and lists of numbers
    (what the service's config holds)."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    scalars = [f"{k} = {value(v)}" for k, v in obj.items() if not isinstance(v, dict) and v is not None]
    out = ("\n".join(scalars) + "\n") if scalars else ""
    for k, v in obj.items():
        if isinstance(v, dict):
            name = f"{prefix}.{k}" if prefix else k
            out += f"\n[{name}]\n" + toml(v, name)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """``cellcal serve`` as a process on a config file; start / kill / stop."""

    def __init__(self, config: Path):
        self.config = config
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.log = config.parent / "service.log"

    def start(self, timeout_s: float = 120.0) -> Service:
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "api.cli", "serve", "--config", str(self.config),
                                          "--port", str(self.port)], stdout=log, stderr=log, start_new_session=True)
        end = time.monotonic() + timeout_s
        while True:
            try:
                if httpx.get(self.url + "/v1/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"the service did not start: {self.log.read_text()[-3000:]}")
            time.sleep(0.1)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=HEADERS, timeout=60.0)

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs, as in a power cut."""
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)


def write_config(tmp: Path, cell: SimCellProcesses, service: dict | None = None, **plan) -> Path:
    keys = tmp / "keys.json"
    keys.write_text(json.dumps({"keys": {hash_key(KEY): {"role": "admin", "name": "e2e"}}}))
    raw = cell.settings_dict()
    raw["service"] = {"data_dir": str(tmp / "data"), "api_key_file": str(keys), **(service or {})}
    raw["plan"].update(plan)
    path = tmp / "cell.toml"
    path.write_text(toml(raw))
    return path


# s: bound on a fake's start (a loaded 2-core machine imports numpy and scipy slowly)
FAKE_START_S = 120.0


@pytest.fixture(params=["abb", "ur"])
def sim_cell(request):
    with SimCellProcesses(request.param, seed=2, startup_timeout_s=FAKE_START_S) as cell:
        yield cell


def robot_listening(cell: SimCellProcesses) -> bool:
    """True when the robot fake accepts connections on its main port (RTDE for a UR, RWS for
    an ABB)."""
    port = 30004 if cell.kind == "ur" else cell.rws_port
    try:
        socket.create_connection((cell.robot_host, port), timeout=5.0).close()
        return True
    except OSError:
        return False


def poll(predicate, timeout_s: float, what: str):
    """``predicate()`` until it is true (every 0.1 s, at most ``timeout_s``); its value."""
    return wait_until(predicate, timeout_s, what, poll_s=0.1)


@pytest.fixture
def service_factory(tmp_path):
    made = []

    def make(cell, service: dict | None = None, **plan) -> Service:
        s = Service(write_config(tmp_path, cell, service, **plan))
        made.append(s)
        return s

    yield make
    for s in made:
        s.stop()


def check(r: httpx.Response, status: int = 200) -> dict:
    assert r.status_code == status, f"{r.request.method} {r.request.url.path}: {r.status_code} {r.text[:500]}"
    return r.json()


def wait_for(client: httpx.Client, cid: str, predicate, timeout_s: float = 240.0) -> dict:
    def progress():
        prog = check(client.get(f"/v1/campaigns/{cid}/progress"))
        return prog if predicate(prog) else None

    return wait_until(progress, timeout_s, f"campaign {cid} reaching the wanted progress", poll_s=0.1)


def control(address: tuple[str, int], **cmd) -> dict:
    """One command to a fake's JSON-lines control port; its reply."""
    with socket.create_connection(address, timeout=10) as s:
        s.sendall((json.dumps(cmd) + "\n").encode())
        reply = s.makefile("rb").readline()
    return json.loads(reply)
