"""The ``main`` of every node: help, environment defaults, init, parameters, spin, shutdown."""

from __future__ import annotations

import ast
import faulthandler
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.callback_groups import CallbackGroup
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription

from couch_interfaces.domains import DomainClaim, claim_domain_id
from couch_interfaces.environment import (
    DISCOVERY_RANGE_VAR,
    FASTDDS2_PROFILES_VAR,
    apply_suite_defaults,
)
from couch_interfaces.errors import (
    ContractError,
    MissingParameterError,
    ParameterError,
    ParameterTypeError,
)
from couch_interfaces.params import (
    NodeHelp,
    ParameterSpec,
    check_tightening,
    check_value,
    coerce_value,
    format_help,
    wants_help,
)

#: Exit status for a command line the node cannot use (as argparse's).
EXIT_USAGE = 2


def init_ros(args: Sequence[str] | None = None, signal_handlers: bool = True) -> None:
    """Apply the suite's environment defaults, then ``rclpy.init``.

    With ``signal_handlers=False``, rclpy's SIGINT and SIGTERM handlers are left out (the
    caller installs them with ``rclpy.signals.install_signal_handlers`` when it is ready).
    """
    apply_suite_defaults()
    rclpy.init(args=None if args is None else list(args),
               signal_handler_options=None if signal_handlers else SignalHandlerOptions.NO)


def log_environment(node: Node) -> None:
    """Log the discovery range, domain and Fast DDS profile this process uses (tests look
    for this line)."""
    profile = 'n/a'
    if 'fastrtps' in os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp'):
        profile = os.environ.get(FASTDDS2_PROFILES_VAR) or 'none'  # the name Fast DDS 2 reads
    node.get_logger().info(
        f'discovery range {os.environ[DISCOVERY_RANGE_VAR]}, '
        f'domain id {node.context.get_domain_id()}, Fast DDS profile {profile}'
    )


def spin_until(node: Node, condition: Callable[[], bool], timeout_s: float,
               period_s: float = 0.05, each: Callable[[], None] | None = None) -> bool:
    """Spin ``node`` until ``condition()`` holds (True) or ``timeout_s`` passes (False),
    calling ``each()`` (if given) before every spin."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return False
        if each is not None:
            each()
        rclpy.spin_once(node, timeout_sec=min(period_s, remaining))
    return True


#: How long after a RuntimeError in the executor a node's own shutdown may take to shut the
#: context down, s.
STOP_SIGNAL_GRACE_S = 1.0
#: The longest a node's spin waits before it looks at a stop signal again, s.
STOP_POLL_S = 0.1


def _shut_down_within(timeout_s: float) -> bool:
    """True once the default context is shut down; False if it is still up after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


class CouchNode(Node):
    """rclpy's Node, whose publishers and subscriptions carry no QoS event handlers unless
    asked for.

    By default rclpy gives every publisher and subscription two handlers (incompatible QoS,
    incompatible type) that only log a warning. Each is a waitable that the Python executor
    enters, counts, adds to the wait set and checks on every wake-up: in the controller, with
    its states at 250 Hz, they cost a third of its CPU (40 % of a core instead of 28 %). The
    suite's own endpoints share the QoS profiles of ``couch_interfaces.qos``; a foreign node
    with an incompatible profile still warns on its side.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.destroying = False  # set once destroy_node() destroys the node's entities
        #: Set by ``finish``: ``run_node`` ends the spin and exits with it.
        self.exit_status: int | None = None
        for service in self.services:
            if service.srv_type in (SetParameters, SetParametersAtomically):
                service.callback = _guard_parameter_values(service.callback,
                                                           service.srv_type is SetParameters)

    def create_publisher(
            self, msg_type: Any, topic: str, qos_profile: QoSProfile | int, *,
            callback_group: CallbackGroup | None = None,
            event_callbacks: PublisherEventCallbacks | None = None,
            qos_overriding_options: QoSOverridingOptions | None = None,
            publisher_class: type[Publisher] = Publisher) -> Publisher:
        return super().create_publisher(
            msg_type, topic, qos_profile, callback_group=callback_group,
            event_callbacks=event_callbacks or PublisherEventCallbacks(
                use_default_callbacks=False),
            qos_overriding_options=qos_overriding_options, publisher_class=publisher_class)

    def create_subscription(
            self, msg_type: Any, topic: str, callback: Callable[[Any], None],
            qos_profile: QoSProfile | int, *, callback_group: CallbackGroup | None = None,
            event_callbacks: SubscriptionEventCallbacks | None = None,
            qos_overriding_options: QoSOverridingOptions | None = None,
            raw: bool = False) -> Subscription:
        return super().create_subscription(
            msg_type, topic, callback, qos_profile, callback_group=callback_group,
            event_callbacks=event_callbacks or SubscriptionEventCallbacks(
                use_default_callbacks=False),
            qos_overriding_options=qos_overriding_options, raw=raw)

    def report_to_new_subscribers(self, publisher: Publisher, report: Callable[[], None],
                                  period_s: float = 0.1) -> None:
        """Call ``report`` (which publishes on ``publisher``) when more subscribers have
        matched than before: a drive's state then reaches a controller that started after
        the drive within ``period_s``, not at the drive's next periodic report (the
        controller waits for it before it resets the drive, see
        ``couch_controller.drive_reports``).

        Polled by a timer, not a matched-event handler: an event handler is one more
        waitable that the executor checks on every wake-up (see the class text); the timer
        costs ten count lookups a second.
        """
        seen = [0]

        def check() -> None:
            count = publisher.get_subscription_count()
            if count > seen[0]:
                report()
            seen[0] = count
        self.create_timer(period_s, check)

    def finish(self, status: int) -> None:
        """End the node by itself with exit ``status`` (a recorder whose disk failed):
        ``run_node`` ends the spin within ``STOP_POLL_S``, destroys the node and returns
        ``exit_status``, which ``destroy_node`` may still change."""
        self.exit_status = status

    def destroy_node(self) -> None:
        """Destroy the node's entities; threads that still publish through
        ``publish_unless_shut_down`` stop quietly from here on."""
        self.destroying = True
        super().destroy_node()


def _unreadable_value(request: Any) -> str | None:
    """Why rclpy cannot read a value of a SetParameters(Atomically) request, or None."""
    for msg in request.parameters:
        try:
            Parameter.from_parameter_msg(msg)
        except (TypeError, ValueError) as err:
            return (f'parameter {msg.name}: a value of type {msg.value.type}, which is not a '
                    f'ROS parameter type ({err})')
    return None


def _guard_parameter_values(callback: Callable[[Any, Any], Any],
                            per_parameter: bool) -> Callable[[Any, Any], Any]:
    """rclpy's set-parameters service callback, refusing a request with a value it cannot read.

    rclpy's own callback raises ValueError for a ParameterValue type it does not know, in
    the executor, and the node dies (found by couch_fuzz).
    """
    def guarded(request: Any, response: Any) -> Any:
        problem = _unreadable_value(request)
        if problem is None:
            return callback(request, response)
        refusal = SetParametersResult(successful=False, reason=problem)
        if per_parameter:
            response.results = [refusal for _ in request.parameters]
        else:
            response.result = refusal
        return response
    return guarded


class _Executor(SingleThreadedExecutor):
    """rclpy's executor, safe to collect when its construction was cut short.

    A stop signal that shuts the context down while ``Executor.__init__`` runs makes the
    construction raise before ``_sigint_gc`` exists; rclpy's ``__del__`` then prints an
    ``AttributeError`` traceback on an ordinary stop.
    """

    def __del__(self) -> None:
        if getattr(self, '_sigint_gc', None) is not None:
            super().__del__()


class _StopRequest:
    """Python's handler of SIGINT and SIGTERM for a node: remember the stop, raise nothing.

    ``run_node`` ends the spin when it sees the request. Python's default (KeyboardInterrupt,
    or death by SIGTERM) would land at whatever bytecode of rclpy's Python code runs at that
    moment, and rclpy's own handler shuts the context down under the node's callbacks.
    """

    def __init__(self) -> None:
        self.requested = threading.Event()

    def __call__(self, signum: int, frame: object) -> None:
        self.requested.set()


def publish_unless_shut_down(node: Node, publisher: Publisher, msg: object) -> bool:
    """Publish ``msg`` from a thread of ``node`` other than the executor's; False once the
    node is being destroyed or the context has shut down.

    A node's ``destroy_node()`` stops its threads, with a timeout, before it destroys its
    publishers; a thread that a busy machine kept from stopping in time (a replay, a serial
    driver's status callback) then publishes on a destroyed publisher (``InvalidHandle``),
    and a context shut down from under it gives ``publisher's context is invalid``. That is
    the ordinary end of the node, not a failure: the caller stops publishing. Any other
    failure propagates.
    """
    if not node.context.ok() or getattr(node, 'destroying', False):
        return False
    try:
        publisher.publish(msg)
    except RuntimeError:  # rclpy's RCLError, InvalidHandle
        if node.context.ok() and not getattr(node, 'destroying', False):
            raise
        return False
    return True


#: What a node does with parameters changed at run time: it gets their new (checked) values
#: by name, once rclpy has stored them, and must not raise.
OnChange = Callable[[dict[str, Any]], None]


def declare_parameters(node: Node, specs: Sequence[ParameterSpec],
                       on_change: OnChange | None = None) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` (with descriptors), check them, and return their values
    by name; from then on, check every change at run time.

    Each value is cleaned by ``check_value`` (an integer given for a float parameter is
    declared as that float; lists are tuples), which a static type cannot say per name:
    hence ``Any``. At run time an integer for a float is converted too; a change to a
    parameter the node reads only at start (``read_only``), a value its spec does not
    allow, or one that loosens a safety bound (``tightens``) is refused with the reason;
    the accepted changes of the others go to ``on_change``.

    Raises:
        ParameterTypeError: a parameter was given with another type than its default's.
        ParameterValueError: a value breaks its spec's constraints.
        MissingParameterError: a required parameter was not given.
        ValueError: a parameter is changeable at run time but ``on_change`` is missing.
    """
    live = [spec.name for spec in specs if not spec.read_only]
    if live and on_change is None:
        msg = (f'{node.get_name()}: {", ".join(live)} can be changed at run time, but no '
               'on_change applies a change')
        raise ValueError(msg)
    values: dict[str, Any] = {}
    for spec in specs:
        value = _declare(node, spec)
        if spec.required and value == spec.ros_default:
            example = spec.example or 'VALUE'
            msg = (f'parameter {spec.name} is required ({spec.describe()}): give it as '
                   f'--ros-args -p {spec.name}:={example}')
            raise MissingParameterError(msg)
        values[spec.name] = check_value(spec, value)
    by_name = {spec.name: spec for spec in specs}
    node.add_pre_set_parameters_callback(lambda params: _as_declared(by_name, params))
    node.add_on_set_parameters_callback(lambda params: _check_change(node, by_name, params))
    if on_change is not None:
        node.add_post_set_parameters_callback(
            lambda params: _apply_change(by_name, params, on_change))
    return values


def _descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    # Not read_only in the ROS sense: rclpy would refuse a change before any callback with
    # 'Trying to set a read-only parameter', which does not say why; _checked_change
    # refuses it with the reason (and additional_constraints says it, for describe).
    constraints = [f'allowed: {spec.allowed_text}'] if spec.allowed_text else []
    constraints.append(spec.run_time_text or 'read at start only')
    return ParameterDescriptor(description=spec.describe(),
                               additional_constraints='; '.join(constraints))


def _declare(node: Node, spec: ParameterSpec) -> Any:
    """Declare one parameter and return its value, with an integer for a float as a float."""
    descriptor = _descriptor(spec)
    try:
        return node.declare_parameter(spec.name, spec.ros_default, descriptor).value
    except InvalidParameterTypeException as err:
        # rclpy keeps the given value only in its overrides, and refuses an integer for a
        # float: coerce_value converts it (or raises the type error), and the parameter is
        # declared with the converted value instead of the override, so its type stays the
        # declared one.
        given = getattr(node, '_parameter_overrides', {}).get(spec.name)
        if given is None:
            msg = f'parameter {spec.name} must be {spec.type_phrase}: {err}'
            raise ParameterTypeError(msg) from err
        value = coerce_value(spec, given.value)
        ros_value = list(value) if isinstance(value, tuple) else value
        return node.declare_parameter(spec.name, ros_value, descriptor,
                                      ignore_override=True).value


def _as_declared(specs: dict[str, ParameterSpec], params: list[Parameter]) -> list[Parameter]:
    """rclpy's pre-set callback: integers given for float parameters as floats (rclpy would
    refuse them as of the wrong type); anything else unchanged."""
    converted = []
    for param in params:
        spec = specs.get(param.name)
        if spec is not None and spec.element_type is float and param.type_ in (
                Parameter.Type.INTEGER, Parameter.Type.INTEGER_ARRAY):
            try:
                value = coerce_value(spec, param.value)
            except ParameterTypeError:
                pass  # rclpy refuses it with the type it expected
            else:
                param = Parameter(param.name, value=list(value) if isinstance(value, tuple)
                                  else value)
        converted.append(param)
    return converted


def _check_change(node: Node, specs: dict[str, ParameterSpec],
                  params: list[Parameter]) -> SetParametersResult:
    """rclpy's on-set callback: refuse a change to a start-only parameter, a value the
    spec does not allow, or one that loosens a safety bound (against the parameter's
    current value), with the reason.

    rclpy asks it once for all the parameters of an atomic request, which is refused whole
    if one of them is refused, and once per parameter of a SetParameters request.

    rclpy's ``use_sim_time`` is start-only too: changed at run time, the node's clock would
    wait for /clock and its timers (control loop, watchdogs, diagnostics) would stop. This
    callback runs before rclpy's time source sees the change (rclpy calls the callbacks
    added last first, and stops at the first refusal).
    """
    node_name = node.get_name()
    for param in params:
        spec = specs.get(param.name)
        if spec is None:
            if (param.name == 'use_sim_time' and node.has_parameter(param.name)
                    and param.value != node.get_parameter(param.name).value):
                return SetParametersResult(successful=False, reason=(
                    f'parameter use_sim_time is read only at start: restart {node_name} '
                    f'with --ros-args -p use_sim_time:={str(param.value).lower()} to '
                    'change it'))
            continue
        if spec.read_only:
            return SetParametersResult(successful=False, reason=(
                f'parameter {spec.name} is read only at start: restart {node_name} with '
                f'--ros-args -p {spec.name}:=VALUE to change it'))
        try:
            check_value(spec, param.value)
            check_tightening(spec, node.get_parameter(spec.name).value, param.value, node_name)
        except ParameterError as err:
            return SetParametersResult(successful=False, reason=str(err))
    return SetParametersResult(successful=True)


def _apply_change(specs: dict[str, ParameterSpec], params: list[Parameter],
                  on_change: OnChange) -> None:
    """rclpy's post-set callback: the node's parameters among ``params`` to ``on_change``."""
    changes = {p.name: check_value(specs[p.name], p.value) for p in params if p.name in specs}
    if changes:
        on_change(changes)


def _usage_error(executable: str, text: str) -> int:
    print(f'{executable}: {text}; see {executable} --help', file=sys.stderr, flush=True)
    return EXIT_USAGE


def _ros_args_problem(err: Exception) -> str:
    """One line from rcl's argument errors (without rcl's source locations)."""
    if isinstance(err, _rclpy.UnknownROSArgsError):
        # rclpy's message is the list's repr: ['--bogus', '-q']
        try:
            unknown = ' '.join(ast.literal_eval(str(err)))
        except (ValueError, SyntaxError, TypeError):
            unknown = str(err)
        return f'unknown ROS argument(s) after --ros-args: {unknown}'
    text = str(err).removeprefix('failed to initialize rcl: ').split('. Error:')[0]
    return f'bad ROS arguments: {text}'


def run_node(factory: Callable[[], Node], args: Sequence[str] | None = None,
             node_help: NodeHelp | None = None) -> int:
    """Create the node from ``factory`` and spin it until SIGINT, SIGTERM or shutdown.

    With ``node_help``, ``-h`` / ``--help`` anywhere on the command line (also after
    ``--ros-args``) prints the help and returns 0 before ``rclpy.init``.

    Returns:
        The process exit code: 0 after a requested shutdown or the help, 2 for ROS
        arguments rcl refuses, a parameter of the wrong type, not allowed or missing, or
        parameters the node refused; the node's ``exit_status`` when it set one
        (``CouchNode.finish``, or in its ``destroy_node``).
    """
    executable = node_help.executable if node_help else os.path.basename(sys.argv[0])
    if node_help is not None and wants_help(sys.argv[1:] if args is None else args):
        print(format_help(node_help), end='', flush=True)
        return 0
    # A stop signal only sets a flag, looked at between callbacks of the spin (and not
    # before it). A signal that rclpy's handler turned into a context shutdown while rclpy
    # built the node or the executor left half-built
    # objects behind (a GuardCondition without its handle, an executor without
    # ``_sigint_gc``) whose ``__del__`` prints tracebacks, and once crashed the process.
    # Blocking the signals is not enough: numpy's BLAS threads, started at import, would
    # take them. Every node's start is short (no waiting in a constructor), so a stop is
    # at most that late.
    stop = _StopRequest()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    # SIGUSR1 prints every thread's stack to stderr: for a node that does not stop, or stalls.
    faulthandler.register(signal.SIGUSR1, all_threads=True, chain=False)
    try:
        return _init_and_spin(executable, factory, args, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _init_and_spin(executable: str, factory: Callable[[], Node],
                   args: Sequence[str] | None, stop: _StopRequest) -> int:
    """``run_node`` from ``rclpy.init`` on (rclpy's own signal handlers are never in)."""
    try:
        init_ros(args, signal_handlers=False)
    except _rclpy.UnknownROSArgsError as err:
        return _usage_error(executable, _ros_args_problem(err))
    except _rclpy.RCLError as err:
        if "Couldn't parse" not in str(err):
            raise
        return _usage_error(executable, _ros_args_problem(err))
    node = None
    try:
        try:
            node = factory()
        except ParameterError as err:
            return _usage_error(executable, str(err))
        except ContractError as err:
            rclpy.logging.get_logger('couch').fatal(f'cannot start: {err}')
            return 2
        log_environment(node)
        executor = _Executor()
        executor.add_node(node)
        # The stop is this process's own, not rclpy's: rclpy's handler shuts the context
        # down from another thread at once, while a callback of the node may still run,
        # and whatever that callback logs or publishes then fails ("Failed to publish log
        # message to rosout: publisher's context is invalid"). Here the signal only sets a
        # flag; the spin ends between callbacks (within STOP_POLL_S), the node is destroyed
        # (its threads stopped) and only then is the context shut down.
        while (not stop.requested.is_set() and node.context.ok()
               and getattr(node, 'exit_status', None) is None):
            executor.spin_once(timeout_sec=STOP_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        # A shutdown of the node's own (a recorder at the end of its duration, from another
        # thread) can land between the executor's context check and its next wait set
        # ("failed to initialize wait set: the given context is not valid"): then it was an
        # ordinary stop. Otherwise it is a failure.
        if not _shut_down_within(STOP_SIGNAL_GRACE_S):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return int(getattr(node, 'exit_status', None) or 0)


def domain_is_quiet(domain_id: int, listen_s: float = 0.5) -> bool:
    """True when no other ROS node answers on ``domain_id`` within ``listen_s``.

    A short-lived participant of its own (own context) listens to discovery; with the
    LOCALHOST range, other participants on this machine announce themselves within about
    40 ms.
    """
    apply_suite_defaults()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        node = rclpy.create_node('couch_domain_probe', context=context,
                                 enable_rosout=False, start_parameter_services=False)
        try:
            deadline = time.monotonic() + listen_s
            while time.monotonic() < deadline:
                others = [n for n, _ in node.get_node_names_and_namespaces()
                          if n != 'couch_domain_probe']
                if others:
                    return False
                time.sleep(0.02)
            return True
        finally:
            node.destroy_node()
    finally:
        context.try_shutdown()


def isolate_domain(say: Callable[[str], None]) -> DomainClaim | None:
    """Give this process (and its children) a ROS domain of its own, unless the user chose.

    With ``ROS_DOMAIN_ID`` set, it is kept (``None`` is returned). Otherwise a domain id that
    no other run of the suite holds and on which no other node answers is claimed, put into
    the environment and announced through ``say``.
    """
    chosen = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if chosen:
        say(f'ROS domain id {chosen} (from ROS_DOMAIN_ID)')
        return None
    claim = claim_domain_id(accept=domain_is_quiet)
    os.environ['ROS_DOMAIN_ID'] = str(claim.domain_id)
    say(f'ROS domain id {claim.domain_id} (a free one; set ROS_DOMAIN_ID to choose)')
    return claim
