"""Real autopilot firmware as processes: where the SITL builds are, and how each instance is started.

``../shared/ardupilot/arducopter`` (ArduCopter SITL) and ``../shared/px4`` (PX4 SITL, its
``bin/`` and ROMFS ``etc/``) are real firmware builds (their READMEs give the commits and
recipes). Each instance runs in a working directory of its own, which it fills with its
parameters, logs and (PX4) its shell's command links.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

SHARED = Path(__file__).resolve().parents[2] / "shared"
ARDUCOPTER = SHARED / "ardupilot" / "arducopter"
PX4_DIR = SHARED / "px4"


class FirmwareNotFound(FileNotFoundError):
    """A firmware build is not where it was looked for; the message names the path."""


def require(path: Path, what: str) -> Path:
    if not Path(path).exists():
        raise FirmwareNotFound(f"{what} not found at {path} (see ../shared/{'ardupilot' if 'ardu' in what else 'px4'}/README.md)")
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


def start_px4(px4_dir: Path, workdir: Path, instance: int, env: dict, log) -> subprocess.Popen:
    """``px4 -d -i N -w WORKDIR ETC`` with ``env`` (airframe, simulator) added to ours."""
    binary = px4_bin(px4_dir, workdir)
    return subprocess.Popen([str(binary), "-d", "-i", str(instance), "-w", str(workdir), str(Path(px4_dir) / "etc")],
                            cwd=workdir, env={**os.environ, **env}, stdout=log, stderr=subprocess.STDOUT)
