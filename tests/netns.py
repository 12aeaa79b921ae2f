"""Separate network hosts for the multi-host tests: Linux network namespaces on one bridge.

Each host is a namespace with its own loopback and one veth interface ``eth0`` at
``10.<net>.0.<k>/24``; the other ends sit on a bridge inside a further namespace (the "switch"),
so nothing is added to the machine's own network namespace and nothing can leave it. All hosts
share one subnet, so no route is needed between them. Creating namespaces needs root (or
CAP_NET_ADMIN and CAP_SYS_ADMIN): :class:`NetnsUnavailable` says why not.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
from dataclasses import dataclass


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be created here (not root, no ``ip``, a container without the rights)."""


@dataclass(frozen=True)
class Host:
    name: str
    netns: str
    address: str

    def command(self, *argv: str) -> list[str]:
        """``argv`` run inside this host's namespace."""
        return ["ip", "netns", "exec", self.netns, *argv]


def _ip(*args: str) -> None:
    run = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if run.returncode != 0:
        raise NetnsUnavailable(f"ip {' '.join(args)}: {run.stderr.strip() or run.returncode}")


@contextlib.contextmanager
def hosts(*names: str):
    """Hosts ``names`` (dict name -> :class:`Host`), removed with their interfaces on exit. Processes
    started in them must be stopped before (a namespace with a process left in it outlives this)."""
    if shutil.which("ip") is None:
        raise NetnsUnavailable("no `ip` command (iproute2)")
    if os.geteuid() != 0:
        raise NetnsUnavailable("network namespaces need root")
    tag = f"mh{os.getpid()}"
    net = 64 + os.getpid() % 128  # a subnet of this test run's own, in case two runs overlap
    switch = f"{tag}-switch"
    created = []
    try:
        _ip("netns", "add", switch)
        created.append(switch)
        _ip("-n", switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", switch, "link", "set", "br0", "up")
        result = {}
        for k, name in enumerate(names, start=1):
            ns = f"{tag}-{name}"
            _ip("netns", "add", ns)
            created.append(ns)
            port = f"p{k}"
            _ip("-n", switch, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", switch, "link", "set", port, "master", "br0", "up")
            address = f"10.{net}.0.{k}"
            _ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
            result[name] = Host(name, ns, address)
        yield result
    finally:
        for ns in reversed(created):  # deleting a namespace deletes its interfaces, and the veth pairs with them
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
