"""Protocol-level fakes of the cell's devices (docs/DESIGN.md, "Devices"), all looking at one
simulated cell: ``scanner`` (a SICK LMS4121R speaking CoLa-B), ``abb`` (an IRC5 or OmniCore
controller: RWS and EGM) and ``ur`` (a UR e-Series controller: RTDE, dashboard, script), on
loopback; ``motion``, the one simulated arm they move; ``control``, their JSON-lines control
port; ``truth``, the cell's own account of a stored campaign; ``inprocess``, the same cell as a
Robot and a Scanner in this process (kind "sim", no sockets) for tests and notebooks."""
