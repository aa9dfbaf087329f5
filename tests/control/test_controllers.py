"""Controller-level checks that need no closed loop."""

from __future__ import annotations

import numpy as np

from thex_sitl.control.config import ControllerConfig
from thex_sitl.control.controllers import ControllerModel, make_controller
from thex_sitl.model import contact
from thex_sitl.model.params import default_vehicle
from thex_sitl.model.so3 import expm_so3, rot_to_quat
from thex_sitl.sim.task import load_task
from thex_sitl.types import Measurement


def test_measured_contact_wrench_equals_the_contact_models_ft_transform() -> None:
    params, task = default_vehicle(), load_task("constrained")
    ctrl = make_controller(ControllerModel.nominal(params, task.wall, task.contact), ControllerConfig())
    rng = np.random.default_rng(4)
    for _ in range(20):
        R = expm_so3(0.3 * rng.normal(size=3))
        ft = rng.normal(size=6) * 5
        meas = Measurement(0.0, np.zeros(3), np.zeros(3), rot_to_quat(R), np.zeros(3),
                           np.zeros(3), np.zeros(6), ft)
        expected = contact.ft_to_contact(ft, R, task.wall.R_WC, params.p_ft_B_m, params.R_B_ft,
                                         params.p_ee_B_m)
        np.testing.assert_allclose(ctrl._measured_contact_wrench(meas, R), expected, atol=1e-12)
