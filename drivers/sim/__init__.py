"""Protocol-level fakes of the cell's devices (shared/DESIGN.md, "Devices"): ``scanner``, a fake
SICK LMS4121R speaking CoLa-B on loopback."""
