"""eval.offset_cost: the pose-term cost of a steady joint offset, against exact kinematic facts."""

import numpy as np
import pytest

from eval import offset_cost as oc
from heracles_jax import rewards, robot


@pytest.fixture(scope="module")
def setup():
    model = robot.load_mj_model(scene=False)
    q = np.zeros(36)
    q[2], q[3] = 0.79, 1.0
    q[7:] = robot.joint_arrays()["default_joint_pos"]
    return model, oc.PoseFK(model), q


def test_no_offset_costs_nothing(setup):
    model, fk, q = setup
    assert oc.frame_errors(fk, q, {}) == dict(root_pos=0.0, body_pos=0.0, body_ori=0.0)
    assert all(v == (0.0, 0.0) for v in oc.offset_cost(q[None], {}, model).values())


def test_knee_offset_turns_exactly_the_bodies_below_the_knee(setup):
    # a knee offset th rotates the knee link and the ankle link (2 of the 14 tracked bodies) by th about the
    # knee axis and nothing else: body_ori = 2 th^2 / 14; the root moves so that the lowest foot stays level
    model, fk, q = setup
    th = -0.4
    e = oc.frame_errors(fk, q, {"left_knee_joint": th})
    np.testing.assert_allclose(e["body_ori"], 2 * th ** 2 / len(robot.TRACKED_BODIES), rtol=1e-6)
    q1 = q.copy()
    q1[fk.qadr["left_knee_joint"]] += th
    _, _, f0 = fk(q)
    _, _, f1 = fk(q1)
    np.testing.assert_allclose(e["root_pos"], (f0 - f1) ** 2, rtol=1e-9)
    cost = oc.offset_cost(q[None], {"left_knee_joint": th}, model)
    cfg = rewards.RewardConfig()
    w, s = cfg.weights[rewards.TERMS.index("body_ori")], cfg.sigmas[rewards.TERMS.index("body_ori")]
    np.testing.assert_allclose(cost["body_ori"][1], w * (1 - np.exp(-e["body_ori"] / s ** 2)))


def test_offset_parsing():
    assert oc.parse_offsets("left_knee=-0.5, right_elbow_joint=0.1") == {"left_knee_joint": -0.5,
                                                                         "right_elbow_joint": 0.1}
    with pytest.raises(ValueError, match="left_kne"):
        oc.parse_offsets("left_kne=0.1")
