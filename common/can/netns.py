"""Private network namespaces for python-can ``udp_multicast``.

``udp_multicast`` carries CAN frames as IP multicast. That is what lets emulated devices and the
HAL talk across processes on a machine without kernel CAN, but multicast must never reach a
real network. twoport therefore opens a ``udp_multicast`` bus only in a network namespace whose
sole interface is the loopback (:func:`loopback_only`), and gives the one way to make one:
``unshare -n`` (root or CAP_SYS_ADMIN), then the loopback up, with multicast, and a route for
224.0.0.0/4 on it (:data:`SETUP`). :func:`command_in_private_namespace` wraps a command so.
"""

from __future__ import annotations

import shutil
import socket
import subprocess

__all__ = ["SETUP", "loopback_only", "interfaces", "command_in_private_namespace",
           "unavailable_reason", "require_loopback_only"]

SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def interfaces() -> list[str]:
    """The network interfaces of this process's namespace (``if_nameindex``; not
    ``/sys/class/net``, which shows the namespace sysfs was mounted in)."""
    try:
        return sorted(name for _, name in socket.if_nameindex())
    except OSError:
        return []


def loopback_only() -> bool:
    """True when this namespace's only network interface is ``lo``: multicast stays here."""
    return interfaces() == ["lo"]


def require_loopback_only(what: str) -> None:
    """Raise ``OSError`` (naming ``what`` and the fix) unless :func:`loopback_only`."""
    if not loopback_only():
        others = ", ".join(i for i in interfaces() if i != "lo") or "none found"
        raise OSError(f"{what} sends IP multicast, so twoport opens it only inside a private "
                      f"network namespace whose only interface is lo (this one has: {others}). "
                      "Run the command through `unshare -n` with the loopback set up, e.g. "
                      "`python -m sim demo --slave-hal can` does it for you as root.")


def command_in_private_namespace(argv: list[str]) -> list[str]:
    """``argv`` run in a new network namespace with the loopback set up for multicast."""
    return ["unshare", "-n", "sh", "-c", SETUP + ' && exec "$@"', "sh", *argv]


def unavailable_reason() -> str:
    """Empty if a private namespace with multicast on lo can be made here, else why not."""
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (util-linux, iproute2)"
    try:
        probe = subprocess.run(command_in_private_namespace(["true"]), capture_output=True,
                               text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"cannot create a network namespace: {exc}"
    if probe.returncode != 0:
        return f"cannot create a network namespace: {probe.stderr.strip() or probe.returncode}"
    return ""
