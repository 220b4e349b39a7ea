"""Node parameters as a table: declared with their defaults, checked, and changed at run time where safe.

Every value is checked here, not by rclpy's static typing: `-p max_age_ms:=200` (an integer for a float) is
taken as 200.0, and anything else of the wrong type or out of range is one line naming the parameter, what
was given and what was expected (the node then exits with code 2). Runtime changes (`ros2 param set`, or an
rclpy parameter client) go through the same check; a parameter that cannot change while the node runs
(checkpoint, device, QoS) is refused with the reason, instead of reporting success and changing nothing.

    SPECS = (Param("max_age_ms", 200.0, "...", check=at_least(0.0), runtime=True), ...)
    values = declare(node, SPECS)                       # dict name -> checked value, or ParamError
    watch(node, SPECS, apply=lambda name, value: ...)   # runtime changes of runtime=True parameters
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from ros_runtime.errors import RosRuntimeError

Value = bool | int | float | str


class ParamError(RosRuntimeError):
    """A parameter value that cannot work; one line: parameter, value given, what is expected."""


@dataclass(frozen=True)
class Param:
    name: str
    default: Value
    help: str
    check: Callable[[Value], str | None] | None = None   # returns what is expected when the value is bad
    runtime: bool = False                                 # may change while the node runs
    choices: tuple[str, ...] = ()


def at_least(lo: float) -> Callable[[Value], str | None]:
    return lambda v: None if v >= lo else f"a number >= {lo:g}"


def above(lo: float) -> Callable[[Value], str | None]:
    return lambda v: None if v > lo else f"a number > {lo:g}"


_KIND = {bool: "a boolean (true/false)", int: "an integer", float: "a number", str: "a string"}


def coerce(spec: Param, value) -> Value:
    """The value as the spec's type (an integer is fine for a float), checked; ParamError otherwise."""
    want = type(spec.default)
    got = value
    if want is float and isinstance(value, int) and not isinstance(value, bool):
        got = float(value)
    if not isinstance(got, want) or (want is int and isinstance(got, bool)):
        raise ParamError(f"parameter {spec.name}: {value!r} ({type(value).__name__}): expected {_KIND[want]}")
    if spec.choices and got not in spec.choices:
        raise ParamError(f"parameter {spec.name}: {value!r}: expected one of {', '.join(spec.choices)}")
    expected = spec.check(got) if spec.check is not None else None
    if expected:
        raise ParamError(f"parameter {spec.name}: {value!r}: expected {expected}")
    return got


def declare(node, specs: tuple[Param, ...]) -> dict[str, Value]:
    """Declare every parameter (dynamic typing, so a wrong type reaches coerce()) and return the checked values."""
    from rcl_interfaces.msg import ParameterDescriptor
    out = {}
    for spec in specs:
        desc = ParameterDescriptor(description=spec.help, dynamic_typing=True,
                                   read_only=False, additional_constraints="" if spec.runtime else "restart to change")
        value = node.declare_parameter(spec.name, spec.default, desc).value
        out[spec.name] = coerce(spec, spec.default if value is None else value)
    return out


def watch(node, specs: tuple[Param, ...], apply: Callable[[str, Value], None]) -> None:
    """Runtime changes: a runtime parameter is checked, then `apply`-ed; any other of ours is refused with
    the reason. Parameters not in `specs` (use_sim_time) are left to rclpy."""
    from rcl_interfaces.msg import SetParametersResult
    by_name = {s.name: s for s in specs}

    def on_set(params) -> SetParametersResult:
        checked = []
        for p in params:
            spec = by_name.get(p.name)
            if spec is None:
                continue
            if not spec.runtime:
                return SetParametersResult(successful=False, reason=(
                    f"{p.name} cannot change while the node runs (it is used at start-up); "
                    f"restart the node with -p {p.name}:=..."))
            try:
                checked.append((p.name, coerce(spec, p.value)))
            except ParamError as e:
                return SetParametersResult(successful=False, reason=str(e))
        for name, value in checked:
            apply(name, value)
            node.get_logger().info(f"parameter {name} := {value!r}")
        return SetParametersResult(successful=True)
    node.add_on_set_parameters_callback(on_set)
