"""Syntax of the addresses a config names: zenoh endpoints and CAN bus channels (pure checks).

Each check returns the value or raises ``ValueError`` whose message says what would be valid;
the schema (:mod:`rover_hil.config.rover`) applies them field by field.
"""

from __future__ import annotations

import ipaddress
import re

from drivers.spec import MULTICAST_INTERFACES

__all__ = ["ZENOH_PROTOCOLS", "check_can_channel", "check_zenoh_endpoint"]

#: transports a zenoh endpoint may name (``<protocol>/<address>``)
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
#: the ones whose address is ``<host>:<port>``
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOSTNAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*")
#: Linux network interface names (IFNAMSIZ - 1 = 15 characters)
_IFNAME = re.compile(r"[A-Za-z0-9_.\-]{1,15}")

_ENDPOINT_HELP = ("valid: <protocol>/<host>:<port>, e.g. tcp/127.0.0.1:7447 or tls/[::1]:7447 "
                  f"(protocols: {', '.join(ZENOH_PROTOCOLS)})")


def _check_host_port(address: str, endpoint: str) -> None:
    if address.startswith("["):
        host, sep, port = address[1:].partition("]:")
        if not sep:
            raise ValueError(f"{endpoint!r}: an IPv6 address needs the form [addr]:port; {_ENDPOINT_HELP}")
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"{endpoint!r}: {host!r} is not an IPv6 address; {_ENDPOINT_HELP}") from None
    else:
        host, sep, port = address.rpartition(":")
        if not sep or not host:
            raise ValueError(f"{endpoint!r} has no <host>:<port>; {_ENDPOINT_HELP}")
        if re.fullmatch(r"[0-9.]+", host):
            try:
                ipaddress.IPv4Address(host)
            except ValueError:
                raise ValueError(f"{endpoint!r}: {host!r} is not an IPv4 address; {_ENDPOINT_HELP}") from None
        elif len(host) > 253 or not _HOSTNAME.fullmatch(host):
            raise ValueError(f"{endpoint!r}: {host!r} is not a host name or address; {_ENDPOINT_HELP}")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{endpoint!r}: port {port!r} is not 0..65535; {_ENDPOINT_HELP}")


def check_zenoh_endpoint(endpoint: str) -> str:
    """``endpoint`` if it is ``<protocol>/<address>[?<metadata>][#<config>]`` with a known protocol
    and (for the IP transports) ``<host>:<port>``; else ``ValueError`` saying what is valid."""
    if not isinstance(endpoint, str) or not endpoint or len(endpoint) > 512:
        raise ValueError(f"{endpoint!r} is not a zenoh endpoint; {_ENDPOINT_HELP}")
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        raise ValueError(f"{endpoint!r} is not a zenoh endpoint (no '/'); {_ENDPOINT_HELP}")
    if proto not in ZENOH_PROTOCOLS:
        raise ValueError(f"{endpoint!r}: unknown protocol {proto!r}; {_ENDPOINT_HELP}")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if not address or any(c.isspace() for c in address):
        raise ValueError(f"{endpoint!r} has no address; {_ENDPOINT_HELP}")
    if proto in _IP_PROTOCOLS:
        _check_host_port(address, endpoint)
    return endpoint


def check_can_channel(interface: str, channel: str) -> str:
    """``channel`` if it suits ``interface``: an IPv4 multicast group (224.0.0.0/4) for the UDP
    multicast interfaces (the port is the bus's own ``port``), a network interface name for
    socketcan, any short name for virtual; else ``ValueError`` saying what is valid."""
    if interface in MULTICAST_INTERFACES:
        group, colon, _ = channel.partition(":")
        try:
            ok = ipaddress.IPv4Address(group).is_multicast and not colon
        except ValueError:
            ok = False
        if not ok:
            hint = " (give the port in 'port', not in the channel)" if colon else ""
            raise ValueError(f"{channel!r} is not an IPv4 multicast group{hint}; valid for {interface}: "
                             "224.0.0.0 to 239.255.255.255, e.g. 239.74.163.2")
    elif interface == "socketcan":
        if not _IFNAME.fullmatch(channel):
            raise ValueError(f"{channel!r} is not a network interface name; valid for socketcan: "
                             "1 to 15 letters, digits, '_', '-' or '.', e.g. can0")
    elif len(channel) > 128 or not channel.isprintable():
        raise ValueError(f"{channel[:40]!r} is not a channel name; valid: up to 128 printable characters")
    return channel
