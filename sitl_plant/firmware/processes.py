"""Real autopilot firmware as processes: where the SITL builds are, and how each instance is started.

``../shared/ardupilot/arducopter`` (ArduCopter SITL) and ``../shared/px4`` (PX4 SITL, its
``bin/`` and ROMFS ``etc/``) are real firmware builds (their READMEs give the commits and
recipes). Each instance runs in a working directory of its own, which it fills with its
parameters, logs and (PX4) its shell's command links.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

# The firmware builds sit beside the checkout (../shared) unless SITL_SHARED_DIR names the
# directory holding ardupilot/ and px4/ (a clone elsewhere, a CI runner's cache).
SHARED_ENV = "SITL_SHARED_DIR"
SHARED = Path(os.environ.get(SHARED_ENV) or Path(__file__).resolve().parents[3] / "shared")
ARDUCOPTER = SHARED / "ardupilot" / "arducopter"
COPTER_PARM = SHARED / "ardupilot" / "copter.parm"  # ArduPilot's Tools/autotest/default_params/copter.parm
PX4_DIR = SHARED / "px4"


KINDS = ("ardupilot", "px4")


@dataclass(frozen=True)
class FirmwareSpec:
    """Which firmware flies a vehicle: ``kind`` (ardupilot, px4) and the build (the arducopter
    binary, or the PX4 directory holding bin/ and etc/)."""

    kind: str
    path: Path


def parse_firmware(text: str | None, n: int) -> tuple[FirmwareSpec | None, ...]:
    """``--firmware``: one entry for every vehicle or one per vehicle, comma-separated, each
    ``ardupilot[=PATH]``, ``px4[=DIR]`` or ``emulated`` (that vehicle keeps its emulated autopilot)."""
    if not text:
        return (None,) * n
    entries = [e.strip() for e in text.split(",")]
    if len(entries) not in (1, n):
        raise ValueError(f"{len(entries)} entries for {n} vehicles (give one, or one per vehicle)")
    specs = []
    for entry in entries:
        kind, _, path = entry.partition("=")
        if kind == "emulated" and not path:
            specs.append(None)
            continue
        if kind not in KINDS:
            raise ValueError(f"{entry!r}: expected ardupilot[=PATH], px4[=DIR] or emulated")
        default = ARDUCOPTER if kind == "ardupilot" else PX4_DIR
        where = Path(path).expanduser() if path else default
        require(where if kind == "ardupilot" else where / "bin" / "px4",
                "the ArduCopter SITL binary" if kind == "ardupilot" else "the PX4 SITL build (bin/px4)")
        specs.append(FirmwareSpec(kind, where.resolve()))
    return tuple(specs) * (n if len(specs) == 1 else 1)


class FirmwareNotFound(FileNotFoundError):
    """A firmware build is not where it was looked for; the message names the path."""


def require(path: Path, what: str) -> Path:
    if not Path(path).exists():
        raise FirmwareNotFound(f"{what} not found at {path} (see ../shared/{'ardupilot' if 'ardu' in what.lower() else 'px4'}/README.md)")
    return Path(path)


def px4_bin(px4_dir: Path, workdir: Path) -> Path:
    """A ``bin/`` in ``workdir`` from which ``px4`` can run its start-up scripts.

    PX4's scripts call its modules as ``px4-<module>`` commands, which the build makes as
    symbolic links to ``px4``; in ``../shared/px4/bin`` they are stored as small files naming
    that target. They are made links again here, next to a link to the binary itself.
    """
    source = require(Path(px4_dir) / "bin" / "px4", "the PX4 SITL binary").parent
    bin_dir = Path(workdir) / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    for entry in source.iterdir():
        target = bin_dir / entry.name
        if target.exists() or target.is_symlink():
            continue
        if entry.name == "px4":
            target.symlink_to(entry.resolve())
        elif entry.name.startswith("px4-") and entry.suffix != ".sh":
            target.symlink_to("px4")
        else:
            shutil.copy(entry, target)
    return bin_dir / "px4"


FILES = Path(__file__).with_name("files")


def px4_romfs(px4_dir: Path, etc: Path, airframes: dict[int, tuple[str, str]], telemetry: bool = True) -> Path:
    """A ROMFS at ``etc``: the build's ``etc/``, linked file by file, with ``airframes`` added
    (number -> (name, text): ``init.d-posix/airframes/<number>_<name>``, picked by PX4_SYS_AUTOSTART)
    and, with ``telemetry``, our ``files/px4-rc.mavlink`` (its ground-station link only, sent to the
    UDP port in PX4_GCS_REMOTE_PORT) in place of the stock one."""
    etc = Path(etc)
    if etc.exists():
        shutil.rmtree(etc)
    shutil.copytree(require(Path(px4_dir) / "etc", "the PX4 ROMFS"), etc,
                    copy_function=lambda source, target: Path(target).symlink_to(Path(source).resolve()))
    if telemetry:
        (etc / "init.d-posix" / "px4-rc.mavlink").unlink()
        shutil.copy(FILES / "px4-rc.mavlink", etc / "init.d-posix" / "px4-rc.mavlink")
    for number, (name, text) in airframes.items():
        (etc / "init.d-posix" / "airframes" / f"{number}_{name}").write_text(text)
    return etc


def start_px4(px4_dir: Path, workdir: Path, instance: int, env: dict, log, etc: Path | None = None) -> subprocess.Popen:
    """``px4 -d -i N -w WORKDIR ETC`` with ``env`` (airframe, simulator) added to ours; ``etc``: a ROMFS
    other than the build's own (default ``px4_dir/etc``)."""
    binary = px4_bin(px4_dir, workdir)
    romfs = Path(etc) if etc is not None else Path(px4_dir) / "etc"
    return subprocess.Popen([str(binary), "-d", "-i", str(instance), "-w", str(workdir), str(romfs)],
                            cwd=workdir, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)


# ArduPilot's SITL home (CMAC, Tools/autotest/locations.txt) at sea level: the plant's rotors know no
# air density, and at CMAC's 584 m ArduCopter would scale its thrust by 1/0.945
# (AP_MotorsMulticopter::get_compensation_gain).
ARDUPILOT_HOME = "-35.363262,149.165237,0,0"  # files/arducopter.parm's COMPASS_DEC is its declination: keep both
# ArduPilot SITL paces itself to --speedup times real time when its physics answers at once
# (SITL::Aircraft::sync_frame_time, SIM_SPEEDUP): at 1 it waits out the 20-30 s of simulated boot
# before it can arm. It waits for the plant's answer to every servo packet all the same, so the
# plant sets the pace: real time, or in lockstep the ground controller's. Nothing in its simulated
# time changes.
ARDUPILOT_SPEEDUP = 100


def start_arducopter(binary: Path, workdir: Path, instance: int, system_id: int, defaults: list[Path],
                     physics_port: int, telemetry_port: int, log) -> subprocess.Popen:
    """One ArduCopter SITL instance on external JSON physics (servo packets to UDP ``physics_port``),
    its MAVLink (SERIAL0) sent to UDP ``telemetry_port``, both on 127.0.0.1, its parameters wiped and
    loaded from ``defaults`` (``libraries/AP_HAL_SITL/SITL_cmdline.cpp`` ``_parse_command_line`` names
    the options). SERIAL1 and SERIAL2 (TCP 5762/5763 + 10 ``instance`` by default) are off: nothing
    here uses them, and another run's instance may hold those ports."""
    require(binary, "the ArduCopter SITL binary")
    command = [str(binary), "-I", str(instance), "--model", "JSON:127.0.0.1", "--sim-port-out", str(physics_port),
               "--sysid", str(system_id), "--defaults", ",".join(str(p) for p in defaults), "-w",
               "--home", ARDUPILOT_HOME, "--speedup", str(ARDUPILOT_SPEEDUP), "--serial0", f"udpclient:127.0.0.1:{telemetry_port}",
               "--serial1", "none", "--serial2", "none"]
    return subprocess.Popen(command, cwd=workdir, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop(procs, timeout_s: float = 2.0) -> None:
    """SIGTERM to each process group, then SIGKILL to what is left after ``timeout_s``. ArduCopter
    acts on SIGTERM only in its main loop, which does not run while it waits for its physics
    (``HAL_SITL::run``), so a stopped plant's instances need the SIGKILL."""
    procs = [p for p in procs if p.poll() is None]
    for proc in procs:
        _signal_group(proc, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for proc in procs:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal_group(proc, signal.SIGKILL)
            proc.wait()


def _signal_group(proc: subprocess.Popen, sig) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        try:
            proc.send_signal(sig)
        except ProcessLookupError:
            pass
