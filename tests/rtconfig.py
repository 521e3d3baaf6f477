"""The shipped rig.toml for real-time dry runs in tests that are not of the IMU and overrun
watchdogs, and the dry run itself (tried again when a starved machine ended it early)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from rig.campaign_proc import CAMPAIGN_IMU_TIMEOUT_S, CAMPAIGN_MAX_OVERRUNS

REPO = Path(__file__).resolve().parent.parent


# The shipped rig.toml's IMU watchdog and overrun lines, and those for real-time dry runs whose
# test is not of those watchdogs: a starved 2-core machine's late twin (a 20 ms FAILSAFE in the
# real-time dry run) or its slow ticks (five overruns in a row) must not end them early. The
# limits are the fault campaign's (rig.campaign_proc). Real IMU loss still stops them, in 100 ms.
_IMU_TIMEOUT = "imu_timeout_s = 0.005 "
_PATIENT_IMU_TIMEOUT = f"imu_timeout_s = {CAMPAIGN_IMU_TIMEOUT_S:g} "
_OVERRUNS = "max_overruns = 5\n"
_PATIENT_OVERRUNS = f"max_overruns = {CAMPAIGN_MAX_OVERRUNS}\n"


def patient_rig_toml(text: str | None = None) -> str:
    """The shipped rig.toml's text (or ``text``, an edited copy of it) with the IMU watchdog
    at 100 ms and 80 overruns in a row, for real-time dry runs in tests that are not of those
    watchdogs."""
    text = (REPO / "rig.toml").read_text() if text is None else text
    assert _IMU_TIMEOUT in text and _OVERRUNS in text
    return text.replace(_IMU_TIMEOUT, _PATIENT_IMU_TIMEOUT).replace(_OVERRUNS, _PATIENT_OVERRUNS)


def realtime_command(duration_s: float, cfg: Path, log: Path, *extra: str) -> list[str]:
    """The argv of ``rig sim --realtime`` for ``duration_s`` on ``cfg``, logging to ``log``."""
    rig = [sys.executable, "-m", "rig", "sim", "--realtime", "--duration", f"{duration_s:g}"]
    return [*rig, *extra, "--config", str(cfg), "--log", str(log)]


def realtime_dry_run(
    text: str, tmp: Path, duration_s: float, *extra: str, tries: int = 1
) -> tuple[subprocess.CompletedProcess[str], Path]:
    """``rig sim --realtime`` on the configuration ``text`` (written to ``tmp/rig.toml``),
    logging to ``tmp/rt.mcap``: the last run and the log's path. A run that ended early is
    tried again, up to ``tries`` runs in all."""
    cfg, log = tmp / "rig.toml", tmp / "rt.mcap"
    cfg.write_text(text)
    for _ in range(tries):
        p = subprocess.run(
            realtime_command(duration_s, cfg, log, *extra),
            capture_output=True,
            text=True,
            timeout=180,
            cwd=tmp,
            check=False,
        )
        if p.returncode == 0:
            break
    return p, log
