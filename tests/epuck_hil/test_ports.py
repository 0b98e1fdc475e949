"""``epuck-hil ports``: which serial ports may be an e-puck, from injected port infos."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest

from epuck_hil import cli
from epuck_hil import ports as P


@dataclass
class FakeInfo:
    """The attributes of pyserial's ListPortInfo that the classifier reads."""

    device: str
    description: str = "n/a"
    product: str | None = None
    interface: str | None = None
    manufacturer: str | None = None
    vid: int | None = None
    pid: int | None = None
    serial_number: str | None = None
    hwid: str = "n/a"


EPUCK2_MAIN = FakeInfo("/dev/ttyACM1", "e-puck2 STM32F407", product="e-puck2 STM32F407",
                       manufacturer="STMicroelectronics", vid=0x0483, pid=0x5740)
GDB = FakeInfo("/dev/ttyACM0", "e-puck2 Programmer", product="e-puck2 Programmer",
               interface="e-puck2 GDB Server", vid=0x1D50, pid=0x6018)
MONITOR = FakeInfo("/dev/ttyACM2", "e-puck2 Programmer", product="e-puck2 Programmer",
                   interface="e-puck2 Serial Monitor", vid=0x1D50, pid=0x6018)
UART = FakeInfo("/dev/ttyS0")
FTDI = FakeInfo("/dev/ttyUSB0", "FT232R USB UART", product="FT232R USB UART",
                manufacturer="FTDI", vid=0x0403, pid=0x6001)
MAC_BT = FakeInfo("/dev/cu.e-puck_3675-COM1", "n/a")


def test_classify_each_kind() -> None:
    main = P.classify(EPUCK2_MAIN)
    assert main.verdict == P.CANDIDATE
    assert main.reason == "e-puck2 main processor over USB (selector 8)"
    assert main.vid == 0x0483 and main.product == "e-puck2 STM32F407"
    for programmer in (GDB, MONITOR):
        report = P.classify(programmer)
        assert report.verdict == P.NOT_THIS_ONE and "not this one" in report.reason
        assert "e-puck2 STM32F407" in report.reason
    assert "GDB" in P.classify(GDB).reason and "monitor" in P.classify(MONITOR).reason
    rfcomm = P.classify(FakeInfo("/dev/rfcomm0", "n/a"))
    assert rfcomm.verdict == P.CANDIDATE
    assert rfcomm.reason == "Bluetooth RFCOMM (e-puck1 channel 1 / e-puck2 channel 2)"
    assert rfcomm.description is None  # "n/a" is pyserial's "unknown"
    assert P.classify(MAC_BT).verdict == P.CANDIDATE
    assert P.classify(UART).verdict == P.UNLIKELY
    assert P.classify(FTDI).verdict == P.UNLIKELY


def test_list_ports_adds_rfcomm_devices_and_sorts() -> None:
    infos = [UART, GDB, EPUCK2_MAIN, MONITOR, FakeInfo("/dev/rfcomm1", "n/a")]
    reports = P.list_ports(infos, rfcomm=lambda: ["/dev/rfcomm0", "/dev/rfcomm1"])
    devices = [r.device for r in reports]
    assert devices == ["/dev/rfcomm0", "/dev/rfcomm1", "/dev/ttyACM1",  # candidates
                       "/dev/ttyACM0", "/dev/ttyACM2",  # the programmer's ports
                       "/dev/ttyS0"]
    assert devices.count("/dev/rfcomm1") == 1  # listed by comports and the glob: once
    assert [r.verdict for r in reports][:3] == [P.CANDIDATE] * 3
    assert reports[0].to_dict()["reason"].startswith("Bluetooth RFCOMM")
    assert P.list_ports([], rfcomm=list) == []


@pytest.fixture
def fake_system(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(P, "_system_ports", lambda: [UART, GDB, EPUCK2_MAIN])
    real = P.list_ports

    def listed(infos=None, rfcomm=lambda: ["/dev/rfcomm0"]):
        return real(infos, rfcomm)

    monkeypatch.setattr(P, "list_ports", listed)


def test_cli_ports_json(fake_system: None, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["ports", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [p["device"] for p in listed] == ["/dev/rfcomm0", "/dev/ttyACM1", "/dev/ttyACM0"]
    assert listed[1]["verdict"] == "candidate" and listed[2]["verdict"] == "not-this-one"
    assert cli.main(["ports", "--json", "--all"]) == 0
    assert [p["device"] for p in json.loads(capsys.readouterr().out)][-1] == "/dev/ttyS0"


def test_cli_ports_text(fake_system: None, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["ports"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    assert lines[0].startswith("/dev/rfcomm0") and "Bluetooth RFCOMM" in lines[0]
    assert "e-puck2 main processor over USB (selector 8)" in lines[1]
    assert "not this one" in lines[2]


def test_cli_ports_none(monkeypatch: pytest.MonkeyPatch,
                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(P, "_system_ports", lambda: [UART])
    real = P.list_ports
    monkeypatch.setattr(P, "list_ports", lambda: real(None, rfcomm=list))
    assert cli.main(["ports"]) == 0
    assert "no serial port looks like an e-puck" in capsys.readouterr().out


def test_real_system_ports_do_not_crash() -> None:
    for report in P.list_ports():
        assert report.verdict in (P.CANDIDATE, P.NOT_THIS_ONE, P.UNLIKELY)
