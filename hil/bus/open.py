"""Open a logical bus from its BusSettings: SocketCAN when the kernel has it, else udp_loopback."""

from __future__ import annotations

import logging
import socket
from pathlib import Path

import can
from can.typechecking import CanFilters

from hil.bus.settings import BusSettings
from hil.bus.udp_loopback import NEED_FILTERS, LoopbackMulticastBus, _set_rcvbuf

log = logging.getLogger("hil.bus")

SYS_NET = Path("/sys/class/net")


class BusOpenError(RuntimeError):
    """A bus could not be opened; the message names the channel and the OS error."""


def _af_can_error() -> OSError | None:
    """None if this kernel lets us create a raw CAN socket, else the error it gave."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return OSError(0, "socket.AF_CAN is not available in this Python")
    try:
        socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return exc
    return None


def resolve_interface(settings: BusSettings, name: str | None = None) -> str:
    """The interface ``open_bus`` will use: "socketcan" or "udp_multicast"; logs the choice once."""
    label = name or settings.channel
    if settings.interface != "auto":
        log.info("bus %s: %s (configured)", label, settings.interface)
        return settings.interface
    dev = SYS_NET / settings.channel
    if not dev.exists():
        why = f"{dev} does not exist"
    elif (err := _af_can_error()) is not None:
        why = f"AF_CAN sockets unavailable (errno {err.errno}: {err.strerror})"
    else:
        log.info("bus %s: socketcan %s (auto: %s exists and AF_CAN works)", label, settings.channel, dev)
        return "socketcan"
    log.info(
        "bus %s: udp_multicast on %s:%d via %s, %s filtering (auto: %s)",
        label,
        settings.group,
        settings.port,
        settings.interface_address,
        settings.filtering,
        why,
    )
    return "udp_multicast"


def open_bus(settings: BusSettings, name: str, can_filters: CanFilters | None = None,
             rcvbuf: int | None = None) -> can.BusABC:
    """Open the bus called ``name`` (e.g. "ctrl"); raises BusOpenError instead of bare OSErrors.

    ``can_filters`` (python-can format, see ``hil.bus.udp_loopback.accept_ids``) are the node's acceptance
    filters: SocketCAN applies them in the kernel, and so does udp_loopback in ``filtering="groups"``
    mode, where they are required; ``None`` then raises BusOpenError whichever interface is chosen, so a
    node that forgot them fails the same way on every machine.

    The interface classes are constructed directly rather than through ``can.Bus``, so a stray ~/can.conf
    or CAN_* environment variable cannot silently change a setting.
    """
    if settings.filtering == "groups" and not can_filters:
        raise BusOpenError(f"bus {name}: {NEED_FILTERS}") from ValueError(NEED_FILTERS)
    kind = resolve_interface(settings, name)
    if kind == "socketcan":
        bus = _open_socketcan(settings, name, can_filters)
        if rcvbuf:
            _set_rcvbuf(bus.socket, rcvbuf)  # type: ignore[attr-defined]
        return bus
    try:
        return LoopbackMulticastBus(
            channel=settings.group,
            port=settings.port,
            interface_address=settings.interface_address,
            hop_limit=settings.hop_limit,
            fd=settings.fd,
            bus_name=name,
            filtering=settings.filtering,
            can_filters=can_filters,
            **({"rcvbuf": rcvbuf} if rcvbuf else {}),
        )
    except (OSError, can.CanError, ValueError) as exc:
        raise BusOpenError(f"bus {name}: cannot open udp_loopback {settings.group}:{settings.port}: {exc}") from exc


def _open_socketcan(settings: BusSettings, name: str, can_filters: CanFilters | None) -> can.BusABC:
    from can.interfaces.socketcan import SocketcanBus  # Linux-only module, so imported on demand

    # A real device's bit rates are set with `ip link ... bitrate`, not through python-can.
    try:
        return SocketcanBus(channel=settings.channel, fd=settings.fd, can_filters=can_filters)
    except OSError as exc:
        # python-can lets the kernel's OSError through (errno 97 EAFNOSUPPORT without CAN support,
        # 19 ENODEV for a missing device), not a CanError.
        raise BusOpenError(
            f"bus {name}: cannot open socketcan channel {settings.channel!r}: errno {exc.errno} ({exc.strerror})"
        ) from exc
    except can.CanError as exc:
        raise BusOpenError(f"bus {name}: cannot open socketcan channel {settings.channel!r}: {exc}") from exc
