"""The fixture kind: which corner the scanner looks at (docs/method.md, "Fixture and one-scan
pose" and "Exterior corner").

``FixtureKind.INNER``: three plates meeting in a concave corner, seen from inside the octant
(each scan crosses three faces, two concave joints). ``FixtureKind.OUTER``: two upright plates
standing on a base plate, seen from outside (floor, wall, wall, floor: concave, convex, concave).

The values are the campaign dataset's ``fixture.kind`` ("inner-corner", "outer-corner",
cellcal/dataset.py). The short words "inner" and "outer" are how the CLI (``--fixture``), the
HTTP API and a plan request (cellcal/plan.py) spell the same two kinds; :meth:`FixtureKind.parse`
reads either spelling and :attr:`FixtureKind.short` gives the short one back.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["DATASET_SPELLINGS", "SHORT_SPELLINGS", "FixtureKind"]


class FixtureKind(StrEnum):
    """The two fixture corners; a str whose value is the dataset's spelling."""

    INNER = "inner-corner"
    OUTER = "outer-corner"

    # Hash as the str it equals (Enum hashes the member's name): a member and its value are
    # one key of a dict or set, and the lookups per scan stay in C.
    __hash__ = str.__hash__

    @property
    def short(self) -> str:
        """"inner" or "outer": the spelling of the CLI, the HTTP API and plan requests."""
        return self.value.removesuffix("-corner")

    @classmethod
    def parse(cls, value, what: str = "kind") -> FixtureKind:
        """The kind named by ``value``: a FixtureKind, "inner-corner" / "outer-corner" or
        "inner" / "outer". Raises ValueError naming ``what`` and the bad value otherwise."""
        if isinstance(value, cls):
            return value
        kind = _SPELLINGS.get(value) if isinstance(value, str) else None
        if kind is None:
            allowed = ", ".join(f"{k.value!r} ({k.short!r})" for k in cls)
            raise ValueError(f"{what} {value!r} is not a fixture kind; allowed: {allowed}")
        return kind


# Every spelling parse reads (extract_corner parses its kind once per scan).
_SPELLINGS = {name: kind for kind in FixtureKind for name in (kind.value, kind.short)}


#: The kinds as campaign.json spells them, and as the CLI, the HTTP API and plan requests do.
DATASET_SPELLINGS: tuple[str, ...] = tuple(k.value for k in FixtureKind)
SHORT_SPELLINGS: tuple[str, ...] = tuple(k.short for k in FixtureKind)
