"""Tests of cellcal.fixture.FixtureKind: one kind, read from each of its spellings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cellcal.corner import labellings
from cellcal.dataset import CampaignWriter, read_campaign
from cellcal.features import extract_corner
from cellcal.fixture import FixtureKind
from cellcal.scan import Scan
from cellcal.sim import Fixture


@pytest.mark.parametrize(
    "spelling, kind",
    [
        ("inner-corner", FixtureKind.INNER),
        ("inner", FixtureKind.INNER),
        ("outer-corner", FixtureKind.OUTER),
        ("outer", FixtureKind.OUTER),
        (FixtureKind.OUTER, FixtureKind.OUTER),
    ],
)
def test_parse_reads_the_dataset_and_the_short_spelling(spelling, kind):
    assert FixtureKind.parse(spelling) is kind


@pytest.mark.parametrize("bad", ["Inner", "inner corner", "", "flat", None, 1, ["inner"]])
def test_parse_refuses_anything_else_naming_what_and_the_value(bad):
    with pytest.raises(ValueError) as e:
        FixtureKind.parse(bad, "settings fixture.kind")
    msg = str(e.value)
    assert msg.startswith(f"settings fixture.kind {bad!r} is not a fixture kind")
    assert "'inner-corner' ('inner'), 'outer-corner' ('outer')" in msg


def test_the_value_is_what_campaign_json_holds_and_short_what_the_cli_takes():
    assert [(k.value, k.short) for k in FixtureKind] == [("inner-corner", "inner"), ("outer-corner", "outer")]
    assert json.dumps({"kind": FixtureKind.OUTER}) == '{"kind": "outer-corner"}'
    assert f"{FixtureKind.INNER}" == "inner-corner"
    # equal to its value, so one key with it in a dict or set
    assert {FixtureKind.INNER: 1}["inner-corner"] == 1 and "outer-corner" in {FixtureKind.OUTER}


def test_a_campaign_reads_its_kind_as_the_enum(tmp_path):
    CampaignWriter.create(tmp_path / "c", {"fixture": {"kind": "outer-corner"}}).close()
    assert read_campaign(tmp_path / "c").fixture_kind is FixtureKind.OUTER
    on_disk = json.loads((tmp_path / "c" / "campaign.json").read_text())
    assert on_disk["fixture"]["kind"] == "outer-corner"


def test_core_entry_points_take_either_spelling_and_name_a_bad_one():
    assert Fixture("outer").kind is Fixture(FixtureKind.OUTER).kind is FixtureKind.OUTER
    assert labellings("inner-corner") == labellings("inner") and len(labellings(FixtureKind.OUTER)) == 2
    scan = Scan(np.zeros(841), np.radians(55), np.radians(1 / 12))
    with pytest.raises(ValueError, match="scan 7: kind 'square' is not a fixture kind"):
        extract_corner(scan, "square", scan_id=7)
