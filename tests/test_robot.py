import shutil

import pytest

from fallrec.training.sim.robot import ROBOTS_DIR, RobotDescriptionError, load_robot


def test_biped_matches_the_paper():
    r = load_robot("biped10")
    m = r.load_model()
    assert m.nu == 10 and r.num_joints == 10
    assert m.body_subtreemass[1] == pytest.approx(7.0)
    assert (m.actuator_forcerange[:, 1] == 14.0).all()
    assert 0.33 <= r.nominal_base_height <= 0.36
    for name in ("head", "imu", "left_foot", "right_foot"):
        m.site(name)
    for key in ("stand", "supine", "prone", "left", "right"):
        m.key(key)


def test_unknown_robot_lists_known_ones():
    with pytest.raises(RobotDescriptionError, match="biped10"):
        load_robot("nonexistent")


def test_description_and_mjcf_mismatch_is_reported(tmp_path):
    for f in ("biped10.xml", "biped10.toml"):
        shutil.copy(ROBOTS_DIR / f, tmp_path / f)
    toml = tmp_path / "biped10.toml"
    toml.write_text(toml.read_text().replace("kp = [20.0,", "kp = [99.0,"))
    with pytest.raises(RobotDescriptionError, match="Kp/Kd of 'left_hip_yaw'"):
        load_robot("biped10", tmp_path).load_model()
