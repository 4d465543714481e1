"""The broker connection's settings: topics, authentication, TLS, and the reconnect backoff."""

from __future__ import annotations

import dataclasses
import ipaddress
import random
import re
import ssl
from collections.abc import Iterator
from pathlib import Path

from companion.config import MqttConfig
from companion.errors import GroundLinkError

PACKET_OVERHEAD_BYTES = 512
"""Allowance above payload + topic for the MQTT fixed header, packet id and v5 properties."""
VEHICLE_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
"""What mqtt.vehicle_id may be: it becomes a topic level."""


def backoff_delays(min_s: float, max_s: float, rng: random.Random) -> Iterator[float]:
    """Reconnect delays: exponential from min_s to max_s, each drawn uniformly from [d/2, d]."""
    d = min_s
    while True:
        yield rng.uniform(d / 2.0, d)
        d = min(max_s, d * 2.0)


@dataclasses.dataclass(frozen=True, slots=True)
class Topics:
    """The three topics of one vehicle: companion/<vehicle_id>/status, /event and /cmd."""

    status: str
    event: str
    cmd: str

    @classmethod
    def for_vehicle(cls, vehicle_id: str) -> Topics:
        base = f"companion/{vehicle_id}"
        return cls(f"{base}/status", f"{base}/event", f"{base}/cmd")


def tls_context(cfg: MqttConfig) -> ssl.SSLContext | None:
    """The TLS context of the broker connection (None without mqtt.tls); GroundLinkError names a bad file."""
    if not cfg.tls:
        return None
    try:
        ctx = ssl.create_default_context(cafile=cfg.tls_ca_file or None)
        if cfg.tls_cert_file:
            ctx.load_cert_chain(cfg.tls_cert_file, cfg.tls_key_file or None)
    except (OSError, ssl.SSLError) as e:
        raise GroundLinkError(f"mqtt TLS files (tls_ca_file / tls_cert_file / tls_key_file): {e}") from None
    return ctx


def broker_password(cfg: MqttConfig) -> str | None:
    """The broker password: mqtt.password_file's first line, else mqtt.password, else None."""
    if cfg.password_file:
        try:
            return Path(cfg.password_file).read_text(encoding="utf-8").strip()
        except (OSError, UnicodeDecodeError) as e:
            raise GroundLinkError(f"mqtt.password_file {cfg.password_file!r}: cannot read: {e}") from None
    return cfg.password or None


def check_authentication(cfg: MqttConfig, password: str | None) -> None:
    """Refuse a broker connection that would be anonymous, unless mqtt.allow_anonymous says so."""
    if cfg.allow_anonymous or (cfg.tls and cfg.tls_cert_file) or (cfg.username and password):
        return
    why = ("mqtt.username is set but there is no password (mqtt.password_file)" if cfg.username else
           "mqtt.tls_cert_file is set but mqtt.tls = false" if cfg.tls_cert_file else
           "no mqtt.username / mqtt.password_file and no TLS client certificate (mqtt.tls_cert_file)")
    raise GroundLinkError(f"MQTT broker connection would be anonymous: {why}. Anyone who can reach the broker "
                          "could then watch and, with a permissive broker, command; configure authentication, "
                          "or set mqtt.allow_anonymous = true on purpose")


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (a password sent there unencrypted stays on the machine)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
