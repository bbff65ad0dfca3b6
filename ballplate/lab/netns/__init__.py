"""Network namespaces as separate hosts: a star topology, packet loss (nftables) and delay (user-space proxy).

One network namespace per process (router, robot, servo, high level, ...). The *hub* (by default the one
called ``router``) is joined to every other namespace by its own veth pair, so every link is a distinct
interface and can be impaired on its own::

        robot 10.201.1.2 ---- 10.201.1.1 \\
        servo 10.201.2.2 ---- 10.201.2.1 -- router (hub, forwards between links)
    highlevel 10.201.3.2 ---- 10.201.3.1 /

Every veth end lives inside a namespace this harness created (nothing is added to the host's namespace),
so the private addresses never meet any real network, and deleting the namespaces removes everything
(links, addresses, nft tables). IPv6 is disabled in the namespaces (no neighbour-discovery noise in
the loss counters). tc netem is not in this kernel: loss is an nftables ``numgen random`` drop rule on the
receiving namespace's ingress (:meth:`Topology.add_loss`); delay is :mod:`ballplate.lab.delay_proxy` running
inside a namespace (:meth:`Topology.start_delay_proxy`).

Typical use (the paper's Test 1 across four "hosts")::

    with Topology(["router", "robot", "servo", "highlevel"]) as topo:
        topo.start_router("router", port=7447)
        topo.add_loss("router", 2.0, peer="robot", dport=7447)          # the image link, robot -> router
        px = topo.start_delay_proxy("highlevel", 7447, topo.router_addr("highlevel", 7447), delay_ms=10)
        topo.spawn("robot", [...], env=topo.bus_env("robot"))
        topo.spawn("highlevel", [...], env={"BALLPLATE_ZENOH_CONNECT": px.endpoint})
        ...
    # every process is stopped and every namespace deleted here, also after an exception

Probes (used by the tests, handy when wiring a run): ``python -m ballplate.lab.netns zenoh-echo`` and
``python -m ballplate.lab.netns zenoh-ping --count N --size B --window W`` (JSON report on stdout), both
connecting to ``BALLPLATE_ZENOH_CONNECT``.

Needs root, iproute2 (``ip netns``) and, for loss, nftables (``nft``).

By concern: :mod:`.topology` (namespaces, veth links, addresses, running processes inside), :mod:`.conditions`
(loss, delay), :mod:`.host` (the host's tools, :func:`unavailable_reason`, :func:`cleanup`) and :mod:`.tools`
(the probes' command line). Here: the names the lab tooling, the tests and docs/NETWORK.md use.
"""
from .conditions import LinkConditions, LossRule, ProxyHandle, Rule
from .host import NetnsError, cleanup, in_netns, system_path, system_tool, unavailable_reason
from .topology import DEFAULT_NAMES, Link, Topology

__all__ = ["DEFAULT_NAMES", "Link", "LinkConditions", "LossRule", "NetnsError", "ProxyHandle", "Rule", "Topology",
           "cleanup", "in_netns", "system_path", "system_tool", "unavailable_reason"]
