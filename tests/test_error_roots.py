"""Every public exception class a package defines derives from that package's one root, so a caller at a
package boundary catches all of that package's failures with one `except` (docs/architecture.md#errors)."""
from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

from emiff_core.errors import EmiffCoreError
from emiff_infra_node.core import InfraNodeError
from emiff_vehicle_node.core import VehicleNodeError
from msg_codec.errors import CodecError
from replay.errors import ReplayError
from ros_runtime.errors import RosRuntimeError

ROOTS = {"replay": ReplayError, "msg_codec": CodecError, "ros_runtime": RosRuntimeError,
         "emiff_infra_node": InfraNodeError, "emiff_vehicle_node": VehicleNodeError, "emiff_core": EmiffCoreError}


def public_errors(package: str) -> list[type]:
    """The public exception classes defined in the package's modules (the __main__ entry points are not imported)."""
    pkg = importlib.import_module(package)
    names = [package] + [m.name for m in pkgutil.walk_packages(pkg.__path__, package + ".")
                         if not m.name.endswith("__main__")]
    found = []
    for name in names:
        mod = importlib.import_module(name)
        found += [c for n, c in inspect.getmembers(mod, inspect.isclass)
                  if issubclass(c, BaseException) and c.__module__ == name and not n.startswith("_")]
    return found


@pytest.mark.parametrize("package", sorted(ROOTS))
def test_public_errors_derive_from_the_package_root(package):
    errors = public_errors(package)
    assert ROOTS[package] in errors                       # the root is found by the same walk, so it is not empty
    stray = [f"{c.__module__}.{c.__qualname__}" for c in errors if not issubclass(c, ROOTS[package])]
    assert stray == [], f"{package}: not under {ROOTS[package].__name__}: {stray}"


def test_known_errors_sit_under_their_roots():
    from emiff_vehicle_node.core import FeatureMismatch, SetupError as VehicleSetupError
    from emiff_infra_node.core import SetupError as InfraSetupError
    from msg_codec.signing import KeyFileError
    from replay.mcap_io import McapIOError
    from replay.mcap_read import McapCorrupt
    from replay.out_path import OutputPathError
    from replay.record import RecordError
    from replay.record_results import RecordResultsError
    from ros_runtime.params import ParamError
    from ros_runtime.qos import QosTextError
    for err in (McapIOError, McapCorrupt, OutputPathError, RecordError, RecordResultsError):
        assert issubclass(err, ReplayError), err
    assert issubclass(FeatureMismatch, VehicleNodeError) and issubclass(VehicleSetupError, VehicleNodeError)
    assert issubclass(InfraSetupError, InfraNodeError) and issubclass(KeyFileError, CodecError)
    assert issubclass(ParamError, RosRuntimeError) and issubclass(QosTextError, RosRuntimeError)
    for err in (OutputPathError, RecordResultsError, McapCorrupt, ParamError, VehicleSetupError):
        assert issubclass(err, ValueError), err            # bad input stays a ValueError for existing handlers
