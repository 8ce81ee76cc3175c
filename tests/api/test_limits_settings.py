"""The config becomes motion limits in one place (api.settings.limits_from_settings): the planner
gets the limits the driver enforces, and a config without [robot] says so."""

import numpy as np
import pytest

from api.planning import plan_request
from api.settings import ConfigError, limits_from_settings, settings_from_dict
from api.simcell import cell_settings_dict, reference_pose


def _raw():
    return cell_settings_dict("ur", "127.0.0.1", ("127.0.0.1", 2112))


def test_the_plan_and_the_driver_get_the_same_limits():
    raw = _raw()
    s = settings_from_dict(raw)
    lim = limits_from_settings(s)
    np.testing.assert_array_equal(lim.workspace_min_mm, raw["robot"]["workspace_box_mm"]["min_mm"])
    np.testing.assert_array_equal(lim.workspace_max_mm, raw["robot"]["workspace_box_mm"]["max_mm"])
    assert lim.speed_cap_mm_s == 1000.0 and lim.max_rotation_deg == 135.0
    # the orientation limit is measured from the taught reference (quaternion in the config: 1e-12)
    np.testing.assert_allclose(lim.reference_R, reference_pose()[:3, :3], atol=1e-12)
    assert plan_request(s).limits.to_json() == lim.to_json()


def test_without_a_reference_there_is_no_orientation_limit_and_without_a_robot_no_limits():
    raw = _raw()
    del raw["plan"]["reference"]
    assert limits_from_settings(settings_from_dict(raw)).reference_R is None
    del raw["robot"]
    with pytest.raises(ConfigError, match=r"no \[robot\] is configured"):
        limits_from_settings(settings_from_dict(raw))
