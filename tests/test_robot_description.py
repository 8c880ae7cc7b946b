"""The URDF generator and the checks that refuse anything but a planar five-link biped."""

import re
from pathlib import Path

import pytest

from hzd_pin.errors import TopologyError, UrdfError
from hzd_pin.robot import FiveLinkRobot, default_urdf_path
from hzd_pin.robot_description import load_parameters, write_urdf

REPO = Path(__file__).resolve().parent.parent
TABLE = REPO / "robot" / "five_link.toml"


def test_committed_urdf_is_the_generator_output(tmp_path):
    out = write_urdf(load_parameters(TABLE), tmp_path / "five_link.urdf")
    assert out.read_text() == (REPO / "robot" / "five_link.urdf").read_text()


def test_packaged_urdf_is_the_committed_one():
    assert default_urdf_path().read_bytes() == (REPO / "robot" / "five_link.urdf").read_bytes()


def test_variant_is_one_table_away(tmp_path):
    """A RABBIT-like variant (heavier torso, longer legs) builds and loads."""
    text = TABLE.read_text()
    text = text.replace("mass = 7.00", "mass = 12.0").replace("length = 0.30      # m, hip to knee", "length = 0.40")
    table = tmp_path / "variant.toml"
    table.write_text(text)
    robot = FiveLinkRobot(write_urdf(load_parameters(table), tmp_path / "variant.urdf"))
    assert robot.total_mass == pytest.approx(12.0 + 2 * (2.69 + 1.33))
    assert robot.segment_lengths()["thigh1"] == pytest.approx(0.40)
    assert robot.standing_height() == pytest.approx(0.23 + 0.40 + 0.30)


def test_bad_parameter_table(tmp_path):
    table = tmp_path / "bad.toml"
    table.write_text(TABLE.read_text().replace("mass = 2.69", "mass = -2.69"))
    with pytest.raises(UrdfError, match=r"thigh\.mass must be > 0, got -2\.69"):
        load_parameters(table)
    table.write_text(TABLE.read_text().replace("com = 0.09 ", "com = 0.50 "))
    with pytest.raises(UrdfError, match=r"shank\.com must lie in \[0, shank\.length=0\.3\]"):
        load_parameters(table)


# ------------------------------------------------------------------ bad URDFs
URDF_TEXT = (REPO / "robot" / "five_link.urdf").read_text()

SIXTH_LINK = """
  <link name="backpack">
    <inertial><origin xyz="0 0 0.1"/><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="backpack_joint" type="revolute">
    <parent link="torso"/><child link="backpack"/><origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit effort="1" velocity="1" lower="-1" upper="1"/>
  </joint>
</robot>"""


def _write(tmp_path, text, name="bad.urdf"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "mutate, error, message",
    [
        (lambda t: t[: len(t) // 2], UrdfError, r"malformed URDF bad\.urdf"),
        (lambda t: t.replace("</robot>", SIXTH_LINK), TopologyError, r"exactly 5 links with mass .* found 6"),
        (lambda t: t.replace('<mass value="2.69"/>', '<mass value="-2.69"/>', 1), TopologyError,
         r"link 'thigh1' has non-positive mass -2\.69"),
        (lambda t: t.replace('iyy="0.00878"', 'iyy="0.0"', 1), TopologyError, r"link 'shank1' has non-positive inertia"),
        (lambda t: t.replace('"foot2"', '"toe2"'), TopologyError, r"missing point-foot frame 'foot2'"),
        (lambda t: re.sub(r'(<joint name="knee1".*?<axis xyz=")0.0 1.0 0.0', r"\g<1>1.0 0.0 0.0", t, flags=re.S),
         TopologyError, r"joint 'knee1' is not revolute about the y axis"),
        (lambda t: t.replace('<mass value="abc"/>', "").replace('<mass value="7.0"/>', '<mass value="abc"/>'),
         UrdfError, r"malformed URDF bad\.urdf: link 'torso'"),
    ],
    ids=["truncated", "sixth-link", "negative-mass", "zero-inertia", "missing-foot", "joint-about-x", "mass-not-a-number"],
)
def test_bad_urdf_is_refused_with_a_one_line_message(tmp_path, mutate, error, message):
    with pytest.raises(error, match=message) as info:
        FiveLinkRobot(_write(tmp_path, mutate(URDF_TEXT)))
    assert "\n" not in str(info.value)


def test_missing_urdf(tmp_path):
    with pytest.raises(UrdfError, match="URDF not found"):
        FiveLinkRobot(tmp_path / "nope.urdf")


def test_minus_y_axis_is_accepted_and_sign_corrected(tmp_path):
    """A URDF whose knee turns about -y reads the same paper angles."""
    text = re.sub(r'(<joint name="knee1".*?<axis xyz=")0.0 1.0 0.0', r"\g<1>0.0 -1.0 0.0", URDF_TEXT, flags=re.S)
    text = text.replace('lower="0.0" upper="2.6"', 'lower="-2.6" upper="0.0"', 1)
    flipped = FiveLinkRobot(_write(tmp_path, text, "flipped.urdf"))
    reference = FiveLinkRobot()
    assert flipped.joint_signs["knee1"] == -1.0
    qf = reference.to_paper(reference.neutral() + 0.3)
    q_ref, q_flip = reference.from_paper(qf), flipped.from_paper(qf)
    assert flipped.foot_position(q_flip, "foot1") == pytest.approx(reference.foot_position(q_ref, "foot1"))
