"""Link conditions: packet loss (nftables ``numgen random`` drop rules, and count-only rules, on a namespace's
ingress) and delay (a :mod:`ballplate.lab.delay_proxy` process inside a namespace). :class:`LinkConditions` is
mixed into :class:`~.topology.Topology`, whose namespaces, links and processes it uses."""
from __future__ import annotations

import json
import logging
import re
import subprocess
from dataclasses import dataclass
from typing import Any

from .host import NFT_CHAIN, NFT_TABLE, NetnsError, _nft_base, _stop_proc

log = logging.getLogger("ballplate.lab.netns")


@dataclass
class Rule:
    """One :meth:`Topology.add_loss` / :meth:`Topology.add_counter` call: its nft rule handles (two for
    ``port=``, one per direction). ``percent`` is None for a counter."""

    topo: "LinkConditions"
    ns: str
    percent: float | None
    match: str
    handles: tuple[int, ...]

    def packets(self) -> int:
        """Packets matched so far: for a loss rule, the packets it dropped."""
        return sum(self.topo._nft_counters(self.ns).get(h, (0, 0))[0] for h in self.handles)

    def bytes(self) -> int:
        return sum(self.topo._nft_counters(self.ns).get(h, (0, 0))[1] for h in self.handles)

    def dropped(self) -> int:
        """Packets this loss rule has dropped so far (nft counter)."""
        return self.packets()

    def remove(self) -> None:
        for h in self.handles:
            self.topo.run(self.ns, ["nft", "delete", "rule", "inet", NFT_TABLE, NFT_CHAIN, "handle", str(h)])
        self.handles = ()


LossRule = Rule


@dataclass
class ProxyHandle:
    """A :mod:`ballplate.lab.delay_proxy` process inside namespace ``ns``."""

    proc: subprocess.Popen
    ns: str
    listen_host: str
    listen_port: int
    target: str
    delay_ms: float

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint a client in ``ns`` connects to (use a routable listen host, not 0.0.0.0)."""
        host = "127.0.0.1" if self.listen_host in ("0.0.0.0", "") else self.listen_host
        return f"tcp/{host}:{self.listen_port}"

    def stop(self, timeout: float = 5.0) -> int | None:
        return _stop_proc(self.proc, timeout)


class LinkConditions:
    """The loss and delay methods of :class:`~.topology.Topology`, which provides the namespaces (``ns``,
    ``link``, ``hub``), running things (``run``, ``python``, ``wait_tcp``) and the state set up in its
    ``__init__`` (``_nft_ready``, ``_rule_seq``, ``_rules``, ``_proxies``)."""

    hub: str
    _nft_ready: set[str]
    _rule_seq: int
    _rules: list[Rule]
    _proxies: list[ProxyHandle]

    def start_delay_proxy(self, ns: str, listen_port: int, target: str, delay_ms: float, *,
                          listen_host: str = "127.0.0.1", down_delay_ms: float | None = None,
                          log_file: Any = None, timeout: float = 20.0) -> ProxyHandle:
        """A :mod:`ballplate.lab.delay_proxy` in namespace ``ns``, accepting on ``listen_host:listen_port`` and
        forwarding to ``target`` (``HOST:PORT`` or ``tcp/HOST:PORT``, as reachable from ``ns``), adding
        ``delay_ms`` each way. Put it in the client's namespace on 127.0.0.1 and point the client at
        ``handle.endpoint``; or in the hub on its link address to delay every client of that port."""
        argv = ["-m", "ballplate.lab.delay_proxy", "--listen", f"{listen_host}:{listen_port}", "--target", target,
                "--delay-ms", f"{delay_ms:g}"]
        if down_delay_ms is not None:
            argv += ["--down-delay-ms", f"{down_delay_ms:g}"]
        p = self.python(ns, argv, stdout=subprocess.DEVNULL,
                        stderr=log_file if log_file is not None else subprocess.DEVNULL)
        host = "127.0.0.1" if listen_host in ("0.0.0.0", "") else listen_host
        self.wait_tcp(ns, host, listen_port, timeout, proc=p)
        handle = ProxyHandle(p, ns, listen_host, listen_port, target, delay_ms)
        self._proxies.append(handle)
        return handle

    # -------------------------------------------------------------- loss
    def _nft(self, name: str, script: str) -> None:
        self.run(name, ["nft", "-f", "-"], input=script)

    def add_loss(self, ns: str, percent: float, *, peer: str | None = None, src: str | None = None,
                 port: int | None = None, dport: int | None = None, sport: int | None = None,
                 proto: str | None = None) -> Rule:
        """Drop ``percent`` % of the packets arriving in namespace ``ns`` (nftables, prerouting at raw
        priority: both packets for ``ns`` itself and, in the hub, packets it forwards; loopback is never
        touched). Resolution 0.01 %. Narrow it down (all conditions combine):

        - ``peer``: only what comes from that namespace. In the hub: everything arriving on ``peer``'s link.
          In a leaf: packets with ``peer``'s source address (``peer=hub``: the router's own traffic).
        - ``src``: only this source address (or prefix, e.g. ``"10.201.1.0/24"``).
        - ``dport`` / ``sport``: only this destination / source port; ``port``: either (two rules).
          With a port, ``proto`` defaults to ``"tcp"``; ``proto`` alone limits to ``tcp``/``udp``/``icmp``.

        The image link robot -> router: ``add_loss("router", 2, peer="robot", dport=7447)``;
        router -> high level: ``add_loss("highlevel", 2, peer="router", sport=7447)``.
        Returns a :class:`Rule` (``dropped()`` counts, ``remove()``)."""
        if not 0.01 <= percent <= 100:
            raise ValueError(f"percent must be in [0.01, 100], got {percent}")
        return self._add_rule(ns, percent, peer=peer, src=src, port=port, dport=dport, sport=sport, proto=proto)

    def add_counter(self, ns: str, *, peer: str | None = None, src: str | None = None, port: int | None = None,
                    dport: int | None = None, sport: int | None = None, proto: str | None = None) -> Rule:
        """Count (never drop) the packets arriving in ``ns`` that match (same conditions as
        :meth:`add_loss`). Inserted at the head of the chain, so it counts what a loss rule then drops too:
        ``Rule.packets()`` / ``Rule.bytes()`` are what was offered on the link."""
        return self._add_rule(ns, None, peer=peer, src=src, port=port, dport=dport, sport=sport, proto=proto)

    def _add_rule(self, ns: str, percent: float | None, *, peer: str | None, src: str | None, port: int | None,
                  dport: int | None, sport: int | None, proto: str | None) -> Rule:
        self.ns(ns)
        if peer is not None:
            self.ns(peer)
            if peer == ns:
                raise ValueError("peer must be another namespace")
        if (port is not None or dport is not None or sport is not None) and proto is None:
            proto = "tcp"
        if proto not in (None, "tcp", "udp", "icmp"):
            raise ValueError(f"proto must be tcp, udp or icmp, not {proto!r}")
        if port is not None and (dport is not None or sport is not None):
            raise ValueError("give either port (both directions) or dport/sport")

        conds = ['iifname != "lo"']
        if peer is not None:
            if ns == self.hub:
                conds.append(f'iifname "{self.link(peer).hub_if}"')
            elif peer == self.hub:
                conds.append(f"ip saddr {self.link(ns).hub_ip}")
            else:
                conds.append(f"ip saddr {self.link(peer).leaf_ip}")
        if src is not None:
            if not re.match(r"^[0-9.]+(/\d{1,2})?$", src):
                raise ValueError(f"src must be an IPv4 address or prefix, not {src!r}")
            conds.append(f"ip saddr {src}")
        if proto is not None:
            conds.append(f"meta l4proto {proto}")
        variants: list[list[str]] = []
        if port is not None:
            variants = [[f"{proto} dport {int(port)}"], [f"{proto} sport {int(port)}"]]
        else:
            v = []
            if dport is not None:
                v.append(f"{proto} dport {int(dport)}")
            if sport is not None:
                v.append(f"{proto} sport {int(sport)}")
            variants = [v]
        if percent is None:
            action, verb, kind = ["counter"], "insert", "count"
        else:
            action = [f"numgen random mod 10000 < {round(percent * 100)}", "counter", "drop"]
            verb, kind = "add", "loss"
        if ns not in self._nft_ready:
            self._nft(ns, _nft_base())
            self._nft_ready.add(ns)
        handles = []
        for v in variants:
            self._rule_seq += 1
            tag = f"{kind}-{self._rule_seq}"
            rule = " ".join(conds + v + action + [f'comment "{tag}"'])
            self._nft(ns, f"{verb} rule inet {NFT_TABLE} {NFT_CHAIN} {rule}\n")
            handle = next((h for h, c in self._nft_rules(ns) if c == tag), None)
            if handle is None:
                raise NetnsError(f"nft rule {tag} not found after adding it in {ns}")
            handles.append(handle)
        match = " ".join(conds[1:] + [" | ".join(" ".join(v) for v in variants if v)]).strip() or "all"
        if percent is not None:
            log.info("loss %.2f%% on %s ingress (%s)", percent, ns, match)
        rule = Rule(self, ns, percent, match, tuple(handles))
        self._rules.append(rule)
        return rule

    def clear_loss(self, ns: str) -> None:
        """Remove every loss (and counter) rule of namespace ``ns``."""
        if ns in self._nft_ready:
            self.run(ns, ["nft", "flush", "chain", "inet", NFT_TABLE, NFT_CHAIN])
        for r in self._rules:
            if r.ns == ns:
                r.handles = ()

    def _nft_json(self, ns: str) -> list[dict[str, Any]]:
        out = self.run(ns, ["nft", "-j", "list", "chain", "inet", NFT_TABLE, NFT_CHAIN]).stdout
        return [e["rule"] for e in json.loads(out).get("nftables", []) if "rule" in e]

    def _nft_rules(self, ns: str) -> list[tuple[int, str]]:
        return [(r["handle"], r.get("comment", "")) for r in self._nft_json(ns)]

    def _nft_counters(self, ns: str) -> dict[int, tuple[int, int]]:
        out = {}
        for r in self._nft_json(ns):
            for e in r.get("expr", []):
                if "counter" in e:
                    out[r["handle"]] = (int(e["counter"]["packets"]), int(e["counter"]["bytes"]))
        return out
