"""``natnet://HOST[:PORT][?multicast=1&up=y|z&local=IP]``: the NatNet address, checked where it is parsed.

``record --mocap`` and ``unit-collect devices --natnet`` both parse here, so every option applies to
both. Errors are :class:`~hardware.errors.MocapSpecError` (a ``ValueError``) naming the spec.
"""

from __future__ import annotations

import ipaddress
from urllib.parse import parse_qs, urlsplit

from hardware.errors import MocapSpecError
from hardware.natnet.protocol import DEFAULT_COMMAND_PORT

#: The options a spec may carry, and the spellings of a flag's two values.
OPTIONS = ("multicast", "up", "local")
FLAGS = dict.fromkeys(("1", "true", "yes", "on"), True) | dict.fromkeys(("0", "false", "no", "off"), False)


def check_port(port: int | str, where: str) -> int:
    """``port`` as an int in 1-65535, else ``MocapSpecError`` naming ``where`` (the spec or option)."""
    try:
        value = int(port)
    except (TypeError, ValueError):
        raise MocapSpecError(f"{where}: port {port!r} is not a number (use 1-65535)") from None
    if not 1 <= value <= 65535:
        raise MocapSpecError(f"{where}: port {value} is out of range (use 1-65535)")
    return value


def parse_natnet_spec(spec: str) -> tuple[str, int, dict[str, str]]:
    """``natnet://HOST[:PORT][?opt=v&...]`` (or plain ``HOST[:PORT]``) -> ``(host, port, options)``.

    The port defaults to Motive's command port 1510; options are checked against the known ones
    (``multicast``, ``up``, ``local``). Raises ``MocapSpecError`` saying what is wrong.
    """
    text = spec.strip()
    url = urlsplit(text if "://" in text else "natnet://" + text)  # the scheme comes out lower case
    if url.scheme != "natnet":
        raise MocapSpecError(f"mocap spec {spec!r}: use natnet://HOST[:PORT]")
    if not url.hostname:
        raise MocapSpecError(f"mocap spec {spec!r} names no host; use natnet://HOST[:PORT]")
    if ":" in url.hostname:
        raise MocapSpecError(
            f"mocap spec {spec!r}: {url.hostname} is an IPv6 address, which NatNet does not support (Motive "
            "streams over IPv4): give Motive's IPv4 address or host name"
        )
    query = {k: v[-1] for k, v in parse_qs(url.query).items()}
    local = query.get("local")
    if local is not None:
        try:
            ipaddress.IPv4Address(local)
        except ValueError:
            raise MocapSpecError(
                f"mocap spec {spec!r}: local={local!r} is not an IPv4 address (give this host's interface "
                "address facing Motive)"
            ) from None
    # The port as typed (urlsplit's .port rejects bad ones with a message that names no spec).
    after_host = url.netloc.rpartition("]")[2] if url.netloc.startswith("[") else url.netloc
    _, colon, port_text = after_host.rpartition(":")
    port = check_port(port_text, f"mocap spec {spec!r}") if colon else DEFAULT_COMMAND_PORT
    unknown = set(query) - set(OPTIONS)
    if unknown:
        raise MocapSpecError(
            f"mocap spec {spec!r}: unknown option(s) {sorted(unknown)}; known: {', '.join(OPTIONS)}"
        )
    return url.hostname, port, query


def client_options(spec: str) -> dict[str, object]:
    """``NatNetClient`` arguments for ``spec``: ``host``, ``command_port``, ``multicast``, ``local_ip``,
    ``up_axis`` (each option checked)."""
    host, port, query = parse_natnet_spec(spec)
    up = query.get("up", "y").lower()
    if up not in ("y", "z"):
        raise MocapSpecError(f"mocap spec {spec!r}: up must be y or z, got {up!r}")
    multicast = query.get("multicast", "0").lower()
    if multicast not in FLAGS:
        raise MocapSpecError(f"mocap spec {spec!r}: multicast must be 1 or 0, got {multicast!r}")
    return {
        "host": host,
        "command_port": port,
        "multicast": FLAGS[multicast],
        "local_ip": query.get("local", "0.0.0.0"),
        "up_axis": up,
    }


__all__ = ["check_port", "client_options", "parse_natnet_spec"]
