"""Start and stop a PX4 SITL build (SIH, the simulator inside PX4) for the tests.

Generic: the build folder comes from $PX4_SITL (a built `px4_sitl_sih` folder: `bin/px4` and the
ROMFS in `etc/`); nothing of PX4 lives in this project. Each run gets a fresh temporary working folder
(its own dataman, parameters and logs; `etc` is a symlink into the build folder) and an instance number
whose ports are free, so runs never share state and never clash. Parameters come from the test as
PX4_PARAM_<NAME> environment variables, which PX4's start-up script applies after the airframe's
defaults. The home (SIH_LOC_LAT0/LON0/H0) and the speed factor (PX4_SIM_SPEED_FACTOR) are fixed at
start: SIH cannot change its speed in flight.

PX4's MAVLink ports for instance N (its ROMFS, px4-rc.mavlink):
- API/offboard link: PX4 binds 14580+N and sends to 14540+N, where the companion listens
  (`udpin://127.0.0.1:<14540+N>`);
- GCS link: PX4 binds 18570+N and sends to 14550 until a ground station speaks: the test's ground
  station sends first (`udpout:127.0.0.1:<18570+N>`) and PX4 answers it there;
- payload, gimbal and the SIH display links (14280+N, 13030+N, 19450+N), unused by the tests.

The process must listen on the loopback interface only: after start-up the launcher reads the sockets
the process owns (/proc/<pid>/fd and /proc/net/{udp,tcp}{,6}) and stops it with an error naming any
socket bound elsewhere. It is stopped by its pid: SIGTERM, then SIGKILL (and gets SIGTERM if the test
process dies first).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from sitl_tests.launcher import SimProcess

ENV_BUILD = "PX4_SITL"
#: PX4's airframe (ROMFS init.d-posix/airframes/10040_sihsim_quadx) and simulator
SIM_MODEL = "sihsim_quadx"
SIMULATOR = "sihsim"
#: SIH's default place (Zurich, PX4's usual SITL home): lat, lon (deg), ground altitude AMSL (m)
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
#: instance numbers tried; from 10 on PX4 sends every offboard link to the same port (14549)
INSTANCES = range(1, 10)
READY_LINE = "Startup script returned successfully"


class Px4Error(RuntimeError):
    """PX4 SITL could not be started, stopped, or listens where it must not."""


def px4_build() -> Path | None:
    """The build folder named by $PX4_SITL, or None when unset."""
    value = os.environ.get(ENV_BUILD, "").strip()
    return Path(value) if value else None


def instance_ports(n: int) -> dict[str, int]:
    """PX4's UDP ports of instance n (its own sockets, and where it sends the API link)."""
    return {"api_remote": 14540 + n, "api": 14580 + n, "gcs": 18570 + n, "payload": 14280 + n,
            "gimbal": 13030 + n, "sih_display": 19450 + n}


def _udp_port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance(taken: set[int] | frozenset[int] = frozenset()) -> int:
    """An instance number whose ports are all free right now."""
    for n in INSTANCES:
        if n not in taken and all(_udp_port_free(p) for p in instance_ports(n).values()):
            return n
    raise Px4Error(f"no PX4 instance in {INSTANCES.start}..{INSTANCES.stop - 1} has all its UDP ports free")


# ---- sockets of a process ---------------------------------------------------------------------------
def _socket_inodes(pid: int) -> set[int]:
    out: set[int] = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            out.add(int(target[8:-1]))
    return out


def _decode_addr(hex_addr: str) -> tuple[str, int]:
    ip_hex, port_hex = hex_addr.split(":")
    raw = bytes.fromhex(ip_hex)
    if len(raw) == 4:
        ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # four little-endian 32-bit words
        ip = socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
    return ip, int(port_hex, 16)


def listening_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of each TCP socket in LISTEN and each bound UDP socket of `pid`."""
    inodes = _socket_inodes(pid)
    found: list[tuple[str, str, int]] = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) < 10 or int(cols[9]) not in inodes:
                continue
            if proto.startswith("tcp") and cols[3] != "0A":  # only listening TCP sockets
                continue
            ip, port = _decode_addr(cols[1])
            found.append((proto, ip, port))
    return found


def is_loopback(ip: str) -> bool:
    return ip.startswith("127.") or ip == "::1" or ip.startswith("::ffff:127.")


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the test process dies (Linux PR_SET_PDEATHSIG), so a
    killed test run leaves no PX4 behind."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass


@dataclass
class Px4Config:
    """How to run one PX4 SITL vehicle."""

    build: Path
    instance: int = 0  # 0: the first free instance from 1 on
    speed_factor: float = 1.0
    #: lat, lon (deg), ground altitude AMSL (m): SIH_LOC_LAT0 / LON0 / H0
    home_lla: tuple[float, float, float] = DEFAULT_HOME
    params: dict[str, float] = field(default_factory=dict)
    workdir: Path | None = None
    nice: int = 10
    start_timeout_s: float = 60.0

    @property
    def ports(self) -> dict[str, int]:
        return instance_ports(self.instance)

    @property
    def url(self) -> str:
        """MAVSDK connection URL of the companion side of the API/offboard link."""
        return f"udpin://127.0.0.1:{self.ports['api_remote']}"

    @property
    def gcs_url(self) -> str:
        """pymavlink URL of a ground station on PX4's GCS link (it sends first)."""
        return f"udpout:127.0.0.1:{self.ports['gcs']}"

    @property
    def system_id(self) -> int:
        """PX4's MAVLink system id: 1 (MAV_SYS_ID, set at start; PX4's start-up script would make it
        instance + 1). The companion's MAVSDK is a component of system 1, as on a vehicle, so PX4 takes its
        STATUSTEXT as its own system's and the ground station sees it."""
        return int(self.params.get("MAV_SYS_ID", 1))

    @property
    def home(self) -> str:
        """'lat,lon,alt,yaw' like ArduPilot's --home (the camera bridge's origin)."""
        lat, lon, alt = self.home_lla
        return f"{lat:.7f},{lon:.7f},{alt:g},0"

    @property
    def speedup(self) -> float:
        return self.speed_factor


class Px4Process(SimProcess):
    """One running PX4 SITL; use as a context manager."""

    def __init__(self, config: Px4Config) -> None:
        self.config = config
        self.proc: subprocess.Popen[bytes] | None = None
        self._own_workdir = config.workdir is None
        self.workdir = config.workdir or Path(tempfile.mkdtemp(prefix="px4-sitl-"))
        self.log_path = self.workdir / "px4.log"

    def binary(self) -> Path:
        return self.config.build / "bin" / "px4"

    def environment(self) -> dict[str, str]:
        cfg = self.config
        lat, lon, alt = cfg.home_lla
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PX4_PARAM_", "PX4_SIM", "PX4_HOME"))}
        env.update({"PX4_SIM_MODEL": SIM_MODEL, "PX4_SIMULATOR": SIMULATOR,
                    "PX4_HOME_LAT": f"{lat:.7f}", "PX4_HOME_LON": f"{lon:.7f}", "PX4_HOME_ALT": f"{alt:g}"})
        if cfg.speed_factor != 1.0:
            env["PX4_SIM_SPEED_FACTOR"] = f"{cfg.speed_factor:g}"
        for name, value in {"MAV_SYS_ID": 1, **cfg.params}.items():
            if not name.replace("_", "").isalnum() or not name.isupper():
                raise Px4Error(f"not a PX4 parameter name: {name!r}")
            env[f"PX4_PARAM_{name}"] = f"{value:g}" if isinstance(value, float) else str(value)
        return env

    def command(self) -> list[str]:
        cfg = self.config
        binary = self.binary()
        if not binary.is_file() or not os.access(binary, os.X_OK):
            raise Px4Error(f"{ENV_BUILD}={cfg.build}: no executable bin/px4 there")
        if not (cfg.build / "etc" / "init.d-posix" / "rcS").is_file():
            raise Px4Error(f"{ENV_BUILD}={cfg.build}: no etc/init.d-posix/rcS (the ROMFS) there")
        # -w: the run's own folder; the ROMFS folder is linked there as etc (px4 makes the symlink)
        return ["nice", "-n", str(cfg.nice), str(binary), "-d", "-i", str(cfg.instance), "-w", str(self.workdir),
                str(cfg.build / "etc")]

    def start(self) -> Px4Process:
        if self.proc is not None:
            raise Px4Error("PX4 already started")
        if self.config.instance == 0:
            self.config.instance = free_instance()
        cmd = self.command()
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(cmd, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, env=self.environment(), start_new_session=True,
                                         preexec_fn=_die_with_parent)
        try:
            self._wait_ready()
            self.check_loopback()
        except BaseException:
            self.stop()
            raise
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.config.start_timeout_s
        while time.monotonic() < deadline:
            if not self.running():
                raise Px4Error(f"PX4 exited during start-up (code {self.returncode}): {self.log_tail()}")
            try:
                text = self.log_path.read_text(errors="replace")
            except OSError:
                text = ""
            if READY_LINE in text:
                time.sleep(0.5)  # the last mavlink instances bind right after the script returns
                return
            time.sleep(0.2)
        raise Px4Error(f"PX4 start-up did not finish within {self.config.start_timeout_s:g} s: {self.log_tail()}")

    def check_loopback(self) -> list[tuple[str, str, int]]:
        """The process's listening sockets; raises Px4Error if any is bound off the loopback interface."""
        assert self.proc is not None
        socks = listening_sockets(self.proc.pid)
        bad = [s for s in socks if not is_loopback(s[1])]
        if bad:
            raise Px4Error("PX4 listens off the loopback interface: " +
                           ", ".join(f"{p} {ip}:{port}" for p, ip, port in bad) +
                           " (the build must bind every socket to 127.0.0.1)")
        if not socks:
            raise Px4Error("PX4 has no socket open after start-up")
        return socks

    def listener(self, topic: str, timeout_s: float = 10.0) -> str:
        """PX4's own view of a uORB topic (`px4-listener <topic> -n 1` through the instance's local
        command socket): what its modules received, e.g. landing_target_pose from the mavlink receiver."""
        if not topic.replace("_", "").isalnum():
            raise Px4Error(f"not a uORB topic name: {topic!r}")
        cmd = [str(self.config.build / "bin" / "px4-listener"), "--instance", str(self.config.instance), topic,
               "-n", "1"]
        try:
            out = subprocess.run(cmd, cwd=self.workdir, capture_output=True, timeout=timeout_s, check=False)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise Px4Error(f"px4-listener {topic}: {e}") from e
        return (out.stdout + out.stderr).decode(errors="replace")

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode
