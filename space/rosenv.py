"""The ROS 2 environment a process needs, arranged by the process itself.

The ROS 2 Jazzy wheels (the ``ros2`` extra) put their shared libraries in the environment's
``lib/`` (and ``site-packages/ros_*.libs``), which the dynamic loader only searches when
``LD_LIBRARY_PATH`` names them, and that is read once, when a process starts. So
:func:`ensure_ros_environment` re-executes the current command with those folders on
``LD_LIBRARY_PATH`` (once: a marker in the environment stops a second time) and with
``RMW_IMPLEMENTATION`` defaulting to ``rmw_fastrtps_cpp``, the RMW the extra installs; a
process already started that way goes on at once. :func:`import_rclpy` and
:func:`require_rosbags` turn a missing wheel into one line naming the extra to install.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from types import ModuleType

from space.errors import SpaceError

EXTRA_HINT = "install the ros2 extra: pip install 'space[ros2]'"
_MARKER = "SPACE_ROS_ENVIRONMENT"


class RosUnavailable(SpaceError):
    """A ROS 2 wheel (or rosbags, mcap) this command needs is not installed."""


def library_dirs(prefix: str | os.PathLike[str] = sys.prefix) -> list[str]:
    """The folders of the environment at ``prefix`` holding the ROS 2 wheels' libraries."""
    prefix = Path(prefix)
    dirs = [prefix / "lib"]
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = prefix / "lib" / version / "site-packages"
    if site.is_dir():
        dirs += sorted(p for p in site.glob("ros_*.libs") if p.is_dir())
    return [str(d) for d in dirs]


def missing_library_dirs(env: dict[str, str] | None = None) -> list[str]:
    """Those of :func:`library_dirs` that ``LD_LIBRARY_PATH`` (of ``env``) does not name."""
    env = os.environ if env is None else env
    present = set(filter(None, env.get("LD_LIBRARY_PATH", "").split(os.pathsep)))
    return [d for d in library_dirs() if d not in present]


def ros_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (the process's by default) with the library folders on ``LD_LIBRARY_PATH``
    first and ``RMW_IMPLEMENTATION`` set if it was not."""
    env = dict(os.environ if env is None else env)
    parts = [*missing_library_dirs(env), *filter(None, env.get("LD_LIBRARY_PATH", "").split(":"))]
    env["LD_LIBRARY_PATH"] = os.pathsep.join(parts)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return env


def ensure_ros_environment() -> None:
    """Re-execute this process with :func:`ros_environment` unless it already has it (or has
    been re-executed once). Call before anything imports rclpy; never returns when it execs."""
    os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if not missing_library_dirs() or os.environ.get(_MARKER):
        return
    env = ros_environment()
    env[_MARKER] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, list(sys.orig_argv), env)


LOOPBACK_PROFILE = Path(__file__).resolve().parent / "dds" / "fastdds_loopback.xml"


def use_discovery(discovery: str) -> str:
    """Set up this process's DDS discovery before rclpy starts (read when a context starts):
    ``loopback`` -> the packaged Fast DDS profile keeping every socket on 127.0.0.1 and
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, unless ``FASTRTPS_DEFAULT_PROFILES_FILE`` is
    already set (a profile of the user's own wins); ``network`` -> Fast DDS's defaults.
    Returns which profile is in use, for the node's ready line."""
    profile = os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")
    if profile:
        return f"profile {profile}"
    if discovery == "loopback":
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(LOOPBACK_PROFILE)
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        return "loopback only"
    return "network"


def _require(name: str, what: str) -> ModuleType:
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise RosUnavailable(f"{what} is not installed ({exc}); {EXTRA_HINT}") from None


def import_rclpy() -> ModuleType:
    """``rclpy`` with the message packages the node publishes; RosUnavailable otherwise."""
    rclpy = _require("rclpy", "ROS 2 (rclpy)")
    _require("geometry_msgs.msg", "ROS 2 geometry_msgs")
    _require("nav_msgs.msg", "ROS 2 nav_msgs")
    return rclpy


def require_rosbags() -> ModuleType:
    """``rosbags`` (CDR, type hashes, MCAP bags); RosUnavailable otherwise."""
    return _require("rosbags.typesys", "rosbags")
