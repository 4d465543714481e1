"""A throwaway mosquitto broker for tests: its own config file, a free loopback port, killed at the end.

Import it from a test module (``from mqtt_broker import Broker, MOSQUITTO``); it never touches a
system broker or service. Tests skip when the mosquitto binary is absent.
"""

from __future__ import annotations

import base64
import getpass
import hashlib
import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

MOSQUITTO: str | None = shutil.which("mosquitto") or next(
    (p for p in ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto") if os.access(p, os.X_OK)), None)
SKIP_REASON = "mosquitto binary not found (apt-get install mosquitto, or `make setup`)"
READY_TIMEOUT_S = 5.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def password_line(user: str, password: str) -> str:
    """One mosquitto password-file line (the PBKDF2-SHA512 "$7$" format of mosquitto_passwd)."""
    salt = os.urandom(12)
    digest = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, 101)
    return f"{user}:$7$101${base64.b64encode(salt).decode()}${base64.b64encode(digest).decode()}"


class Broker:
    """One mosquitto process. `users` enables the password file; `acl` is the ACL file's text;
    `tls` is (certfile, keyfile) for a TLS-only listener. `start`, `kill` and `start` again reuse
    the same port, like a broker that crashed and came back."""

    def __init__(self, workdir: Path, *, users: dict[str, str] | None = None, acl: str | None = None,
                 tls: tuple[Path, Path] | None = None, allow_anonymous: bool = True) -> None:
        if MOSQUITTO is None:
            raise RuntimeError(SKIP_REASON)
        self.dir = workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.log = self.dir / "mosquitto.log"
        self.proc: subprocess.Popen[bytes] | None = None
        lines = [f"listener {self.port} 127.0.0.1",
                 f"allow_anonymous {'true' if allow_anonymous else 'false'}",
                 "persistence false",
                 f"log_dest file {self.log}",
                 "log_type error", "log_type warning", "log_type notice", "log_type information",
                 f"user {getpass.getuser()}"]  # only matters when run as root: do not switch users
        if users is not None:
            pw = self.dir / "passwd"
            pw.write_text("".join(password_line(u, p) + "\n" for u, p in users.items()))
            pw.chmod(0o600)
            lines.append(f"password_file {pw}")
        if acl is not None:
            af = self.dir / "acl"
            af.write_text(acl)
            af.chmod(0o600)
            lines.append(f"acl_file {af}")
        if tls is not None:
            lines += [f"certfile {tls[0]}", f"keyfile {tls[1]}"]
        self.conf = self.dir / "mosquitto.conf"
        self.conf.write_text("\n".join(lines) + "\n")

    def start(self) -> Broker:
        assert MOSQUITTO is not None
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                raise RuntimeError(f"mosquitto exited ({self.proc.returncode}): {err}{self.log_text()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return self
            except OSError:
                time.sleep(0.02)
        self.kill()
        raise RuntimeError(f"mosquitto did not listen on {self.port} within {READY_TIMEOUT_S} s: {self.log_text()}")

    def kill(self) -> None:
        """SIGKILL: the broker dies without closing anything cleanly."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=5)
        if self.proc is not None and self.proc.stderr:
            self.proc.stderr.close()

    def log_text(self) -> str:
        try:
            return self.log.read_text(errors="replace")[-2000:]
        except OSError:
            return ""


def self_signed_cert(workdir: Path, cn: str = "127.0.0.1") -> tuple[Path, Path] | None:
    """A certificate and key for `cn` (an IP) made with the openssl tool; None without openssl."""
    openssl = shutil.which("openssl")
    if openssl is None:
        return None
    cert, key = workdir / "cert.pem", workdir / "key.pem"
    subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", f"/CN={cn}",
                    "-addext", f"subjectAltName=IP:{cn}"],
                   check=True, capture_output=True, timeout=30)
    return cert, key
