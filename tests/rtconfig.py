"""The shipped rig.toml for real-time dry runs in tests that are not of the IMU watchdog."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


# The shipped rig.toml's IMU watchdog line, and the one for real-time dry runs whose test is
# not of the watchdog: a starved 2-core machine's late twin (a 20 ms FAILSAFE in the real-time
# dry run) must not end them early. Real IMU loss still stops them, in 100 ms.
_IMU_TIMEOUT = "imu_timeout_s = 0.005 "
_PATIENT_IMU_TIMEOUT = "imu_timeout_s = 0.1 "


def patient_rig_toml(text: str | None = None) -> str:
    """The shipped rig.toml's text (or ``text``, an edited copy of it) with the IMU watchdog
    at 100 ms, for real-time dry runs in tests that are not of the watchdog."""
    text = (REPO / "rig.toml").read_text() if text is None else text
    assert _IMU_TIMEOUT in text
    return text.replace(_IMU_TIMEOUT, _PATIENT_IMU_TIMEOUT)
