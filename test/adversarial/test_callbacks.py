"""Arbitrary values into every callback of the controller and the plant node, in process.

Hypothesis builds messages with any float (NaN, ±inf, huge, tiny, subnormal), stamps from
zero to far in the future, and frame ids right and wrong, and hands them straight to the
nodes' subscription and service callbacks. No callback may raise (an exception in a
callback kills the executor, hence the node), and with the enable never pressed nothing may
be commanded: no correction planned, no tracking reference, the controller still disabled;
the plant's reference stays finite and within the model's joint limits.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped, TransformStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from couch_interfaces import names
from couch_kinematics.models import load_model

# A norm of 1e308-sized components overflows to inf (and is refused as such): numpy warns.
pytestmark = pytest.mark.filterwarnings('ignore:overflow encountered:RuntimeWarning')

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


#: A stamp: (seconds, nanoseconds) as given, or an offset from the present (ns) to be
#: resolved when the message is made (a strategy must not read the clock).
STAMPS = st.one_of(st.tuples(st.just(0), st.just(0)),
                   st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 999_999_999)),
                   st.integers(-5 * 10**9, 5 * 10**9))


def header(msg: object, stamp: tuple[int, int] | int, frame: str) -> None:
    if isinstance(stamp, int):
        ns = time.time_ns() + stamp
        stamp = (ns // 10**9, ns % 10**9)
    msg.header.stamp.sec, msg.header.stamp.nanosec = stamp  # type: ignore[attr-defined]
    msg.header.frame_id = frame  # type: ignore[attr-defined]


FRAMES = st.sampled_from([names.FRAME_ROOM, names.FRAME_TABLE_TOP, '', 'map', 'x' * 300])


@st.composite
def transforms(draw: st.DrawFn) -> TransformStamped:
    msg = TransformStamped()
    header(msg, draw(STAMPS), draw(FRAMES))
    msg.child_frame_id = draw(FRAMES)
    t, r = msg.transform.translation, msg.transform.rotation
    t.x, t.y, t.z = draw(FLOATS), draw(FLOATS), draw(FLOATS)
    r.x, r.y, r.z, r.w = draw(FLOATS), draw(FLOATS), draw(FLOATS), draw(FLOATS)
    return msg


@st.composite
def poses(draw: st.DrawFn) -> PoseStamped:
    msg = PoseStamped()
    header(msg, draw(STAMPS), draw(FRAMES))
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = draw(FLOATS), draw(FLOATS), draw(FLOATS)
    q.x, q.y, q.z, q.w = draw(FLOATS), draw(FLOATS), draw(FLOATS), draw(FLOATS)
    return msg


@st.composite
def points(draw: st.DrawFn) -> PointStamped:
    msg = PointStamped()
    header(msg, draw(STAMPS), draw(FRAMES))
    msg.point.x, msg.point.y, msg.point.z = draw(FLOATS), draw(FLOATS), draw(FLOATS)
    return msg


def joint_states(model: str) -> st.SearchStrategy[JointState]:
    right = list(names.joint_names(model))

    @st.composite
    def build(draw: st.DrawFn) -> JointState:
        msg = JointState()
        header(msg, draw(STAMPS), draw(FRAMES))
        n = draw(st.sampled_from([0, 1, 5, 6, 7, 50]))
        msg.name = draw(st.sampled_from([right, right[::-1], [f'j{k}' for k in range(n)],
                                         right[:n]]))
        for field in ('position', 'velocity', 'effort'):
            size = draw(st.sampled_from([0, len(msg.name), n]))
            setattr(msg, field, [draw(FLOATS) for _ in range(size)])
        return msg

    return build()


@st.composite
def diagnostics(draw: st.DrawFn) -> DiagnosticArray:
    msg = DiagnosticArray()
    header(msg, draw(STAMPS), '')
    status = DiagnosticStatus(name=draw(st.sampled_from(['couch_plant', 'couch_bridge', 'x'])),
                              message=draw(st.text(max_size=20)))
    status.values = [KeyValue(key=names.DRIVE_STATE_KEY,
                              value=draw(st.sampled_from(['running', 'stopped', 'estop',
                                                          'fault', 'banana', ''])))]
    msg.status = [status]
    return msg


@pytest.fixture(scope='module')
def default_context() -> Iterator[None]:
    rclpy.init(domain_id=int(os.environ['ROS_DOMAIN_ID']))
    try:
        yield
    finally:
        rclpy.try_shutdown()


@pytest.fixture(scope='module')
def controller(default_context: None) -> Iterator[object]:
    from couch_controller.controller_node import ControllerNode

    node = ControllerNode()
    try:
        yield node
    finally:
        node.destroy_node()


@SETTINGS
@given(request=transforms(), tumour=points(), pose=poses(), joints=joint_states('hexapod'),
       diag=diagnostics(), service=st.sampled_from(['stop', 'estop', 'reset', 'enable_off']))
def test_the_controller_lives_and_commands_nothing_while_disabled(
        controller: object, request: TransformStamped, tumour: PointStamped, pose: PoseStamped,
        joints: JointState, diag: DiagnosticArray, service: str) -> None:
    from couch_controller.motion import MotionState

    node = controller
    node.on_joints(joints)
    node.on_pose(pose)
    node.on_request(request)
    node.on_tumour(tumour)
    node.on_diagnostics(diag)
    if service == 'enable_off':
        node.on_enable(SetBool.Request(data=False), SetBool.Response())
    else:
        getattr(node, f'on_{service}')(Trigger.Request(), Trigger.Response())
    node.on_tick()
    core = node.core  # the pure executor that decides
    assert core.plan is None and core.last_reference is None
    assert core.supervisor.state in (MotionState.DISABLED, MotionState.STOPPED,
                                     MotionState.ESTOP)


@pytest.fixture(scope='module')
def plant(default_context: None) -> Iterator[object]:
    from couch_sim.plant.node import PlantNode

    node = PlantNode()
    try:
        yield node
    finally:
        node.destroy_node()


@SETTINGS
@given(setpoint=joint_states('hexapod'), pose=poses())
def test_the_plant_lives_and_keeps_a_reference_within_the_limits(
        plant: object, setpoint: JointState, pose: PoseStamped) -> None:
    node = plant
    node.on_setpoint(setpoint)
    node.on_pose(pose)
    with node.lock:
        reference = node.plant.reference.copy()
    assert np.all(np.isfinite(reference))
    load_model('hexapod').check_joints(reference[0] if reference.ndim == 2 else reference)
