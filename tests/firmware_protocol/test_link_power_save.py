"""The link's answer to the e-puck1 power save: fewer Ds below 601 steps/s (``power_save``)."""

from __future__ import annotations

import pytest

import firmware_protocol  # noqa: F401  (registers epucksim://)
from firmware_protocol.link import EpuckLink, LinkSettings, Transaction

URL = "epucksim://?dialect={dialect}&latency_ms=0&jitter_ms=0&baud=0"


def _drives(records: list[Transaction]) -> list[bytes]:
    return [r.tx for r in records if r.ok and r.command in ("-D-Q", "-Q")]


def test_rate_sends_at_most_so_many_ds_per_second() -> None:
    clock = [100.0]
    settings = LinkSettings(power_save="rate", power_save_rate_hz=5.0)
    with EpuckLink(URL.format(dialect="epuck1"), settings) as link:
        sim = link.port.simulator  # type: ignore[union-attr]
        link.drive_and_read(300, 200)
        link._clock = lambda: clock[0]  # type: ignore[method-assign]  (the link's own time)
        link._last_drive = clock[0]
        clock[0] += 0.1
        link.drive_and_read(400, 100)  # 0.1 s after the last D: not yet
        assert sim.clamped_speeds == (300, 200)
        clock[0] += 0.15
        link.drive_and_read(400, 100)  # 0.25 s: sent
        assert sim.clamped_speeds == (400, 100)
        link.drive_and_read(700, 650)  # 601 and above, but from a slow wheel: not yet
        assert sim.clamped_speeds == (400, 100)
        clock[0] += 0.25
        link.drive_and_read(700, 650)
        link.drive_and_read(710, 660)  # both at 601 and above: sent (no power save there)
        assert sim.clamped_speeds == (710, 660)
        link.drive_and_read(0, 0)  # a stop: always sent
        assert sim.clamped_speeds == (0, 0)


def test_no_answer_on_the_e_puck2() -> None:
    settings = LinkSettings(power_save="rate")
    with EpuckLink(URL.format(dialect="epuck2"), settings) as link:
        link.drive_and_read(300, 200)
        link.drive_and_read(301, 201)
        assert link.port.simulator.clamped_speeds == (301, 201)  # type: ignore[union-attr]


def test_power_save_setting_is_checked() -> None:
    with pytest.raises(ValueError, match="power_save"):
        LinkSettings(power_save="sometimes")
