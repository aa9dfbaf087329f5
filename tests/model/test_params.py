import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sitl_models import data_path
from thex_sitl.model.params import ParameterError, default_vehicle, load_vehicle, parse_vehicle


def _doc():
    with data_path("fiber_thex", "vehicle.toml").open("rb") as fh:
        return tomllib.load(fh)


def test_shipped_vehicle_loads_with_si_units():
    p = default_vehicle()
    assert p.mass_kg == 2.0
    assert math.isclose(p.c_f, 9.9e-4 / (2 * math.pi) ** 2)
    assert math.isclose(p.omega_max_rad_s, 110 * 2 * math.pi)
    assert math.isclose(p.c_tau / p.c_f, 0.0192)
    np.testing.assert_allclose(np.diag(p.inertia_kg_m2), [0.0619, 0.4647, 0.4716])


@pytest.mark.parametrize(
    ("section", "key", "value", "message"),
    [
        ("body", "mass_kg", -1.0, "'mass_kg' must be > 0"),
        ("body", "mass_kg", float("nan"), "'mass_kg' must be finite"),
        ("body", "mass_kg", "2.0", "'mass_kg' must be a number"),
        ("body", "inertia_diag_kg_m2", [1.0, 2.0], "list of 3 numbers"),
        ("rotors", "speed_max_rps", 10.0, "must exceed 'speed_min_rps'"),
        ("rotors", "spin", [1, 1, 1, 1, 1, 2], "+1 or -1"),
        ("rotors", "count", 4, "'count' must be 6"),
        ("rotors", "thrust_rate_min_N_s", 5.0, "must be < 0"),
    ],
)
def test_bad_values_name_file_and_key(section, key, value, message):
    doc = _doc()
    doc[section][key] = value
    with pytest.raises(ParameterError, match=r"vehicle\.toml") as exc:
        parse_vehicle(doc, source="vehicle.toml")
    assert message in str(exc.value)


def test_missing_key_and_missing_file(tmp_path):
    doc = _doc()
    del doc["rotors"]["tilt_deg"]
    with pytest.raises(ParameterError, match=r"\[rotors\]: missing key 'tilt_deg'"):
        parse_vehicle(doc, source="x.toml")
    with pytest.raises(ParameterError, match="not found"):
        load_vehicle(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("mass_kg = = 3\n")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_vehicle(bad)


def test_params_are_frozen():
    p = default_vehicle()
    with pytest.raises(AttributeError):
        p.mass_kg = 3.0  # type: ignore[misc]


def test_coplanar_untilted_rotors_are_rejected_as_rank_deficient():
    doc = _doc()
    doc["rotors"]["tilt_deg"] = 0.0
    with pytest.raises(ParameterError, match="rank-deficient"):
        parse_vehicle(doc, source="flat.toml")


def test_vehicle_that_cannot_hover_is_refused_with_the_numbers():
    doc = _doc()
    doc["body"]["mass_kg"] = 7.0  # hover needs 696.9 rad/s > ω_max = 691.2
    with pytest.raises(ParameterError) as exc:
        parse_vehicle(doc, source="heavy.toml")
    msg = str(exc.value)
    assert "heavy.toml [body]: 'mass_kg' = 7" in msg and "cannot hover" in msg
    assert "696.9 rad/s" in msg and "lifts at most" in msg


def test_hover_margin_and_lift_capacity_are_consistent():
    """The stated capacity is the mass at which the most loaded rotor sits exactly on the
    margin: 1 % below it loads, 1 % above it is refused."""
    from thex_sitl.model.allocation import THRUST_MARGIN
    from thex_sitl.model.wrench import hover_omega2

    p = default_vehicle()
    top = (p.omega_max_rad_s**2) - THRUST_MARGIN * (p.omega_max_rad_s**2 - p.omega_min_rad_s**2)
    m_cap = p.mass_kg * top / float(hover_omega2(p).max())
    doc = _doc()
    doc["body"]["mass_kg"] = 0.99 * m_cap
    parse_vehicle(doc, source="ok.toml")
    doc["body"]["mass_kg"] = 1.01 * m_cap
    with pytest.raises(ParameterError, match=f"lifts at most {m_cap:.2f} kg"):
        parse_vehicle(doc, source="heavy.toml")


def test_nearly_under_actuated_tilt_is_refused_unless_overridden():
    doc = _doc()
    doc["rotors"]["tilt_deg"] = 2.8  # yaw torque per rotor vanishes at 2.818°
    with pytest.raises(ParameterError, match=r"'tilt_deg' = 2.8: cond\(G\) = 7.9\de\+03 exceeds 100"):
        parse_vehicle(doc, source="tilt.toml")
    p = parse_vehicle(doc, source="tilt.toml", allow_ill_conditioned=True)
    from thex_sitl.model.params import cond_G

    assert cond_G(p) > 7e3
    assert cond_G(default_vehicle()) == pytest.approx(8.15, abs=0.01)


def test_unknown_or_misspelt_keys_and_sections_are_refused(tmp_path: Path) -> None:

    text = Path(data_path("fiber_thex", "vehicle.toml")).read_text()
    bad = tmp_path / "v.toml"
    bad.write_text(text.replace("torque_range_N_m = 10.0", "torque_range_N_m = 10.0\ntool_mas_kg = 0.2"))
    with pytest.raises(
        ParameterError,
        match=r"\[ft_sensor\]: unknown key\(s\) 'tool_mas_kg' "
        r"\(did you mean 'tool_mass_kg'\?\)",
    ):
        load_vehicle(bad)
    bad.write_text(text + "\n[battery]\ncells = 6\n")
    with pytest.raises(ParameterError, match=r"v.toml: unknown section\(s\) 'battery'"):
        load_vehicle(bad)
    bad.write_text(text.replace("mass_kg = 2.0", "mass_kg = 2.0\nmass_g = 2000"))
    with pytest.raises(ParameterError, match=r"\[body\]: unknown key\(s\) 'mass_g'"):
        load_vehicle(bad)
    bad.write_text(
        text.replace(
            "torque_range_N_m = 10.0",
            "torque_range_N_m = 10.0\ntool_mass_kg = 0.2\ntool_com_S_m = [0.05, 0, 0]",
        )
    )
    assert load_vehicle(bad).tool_mass_kg == 0.2  # every documented key still loads
