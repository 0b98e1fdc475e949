"""e-puck physical constants and per-dialect limits (docs/protocol.md §2.1, §3.2, §4)."""

from __future__ import annotations

import math
from dataclasses import dataclass

BAUD = 115200
"""Serial speed of every e-puck link (8N1: 10 bits per byte)."""

BYTE_TIME_S = 10.0 / BAUD
"""Wire time of one byte at 115200 8N1 (~87 µs)."""

BANNER = (
    b"\x0c\x07WELCOME to the SerCom protocol on e-Puck\r\n"
    b'the EPFL education robot type "H" for help\r\n'
)
"""Start-up banner printed by every firmware after power-on or reset (§1.3)."""

COMMAND_NOT_FOUND = b"z,Command not found\r\n"
"""Reply to an unknown ASCII command."""

# V replies (§2.1): first line, and the optional second line.
VERSION_BTCOM_113 = "v,Version 1.1.3 September 2006"
VERSION_BTCOM_20 = "v,Version 2.0.0 January 2008"
VERSION_ASERCOM_122 = "v,Version 1.2.2 August 2008 GCtronic"
VERSION_WEBOTS_153 = "v,Version 1.5.3 November 2016 (Webots)"
VERSION_ASERCOM_2 = "v,Version 2.0 January 2018 GCtronic"
HW_VERSION_EPUCK2 = "HW version: FFF7"


@dataclass(frozen=True)
class DialectSpec:
    """What differs between the e-puck1 and e-puck2 firmware for a host driver."""

    name: str
    speed_limit: int
    ascii_counter_bits: int
    binary_counter_bits: int = 16
    steps_per_rev: int = 1000
    wheel_diameter_m: float = 0.041
    axle_m: float = 0.053
    step_clock_hz: float = 10000.0
    """Tick rate that quantises the step period (e-puck1 agenda 10 kHz; e-puck2 50 kHz per step)."""
    reset_replies: bool = True
    """e-puck1 answers R with `r` and a banner; e-puck2 ignores R silently."""
    longest_binary_payload: int = 35
    """Payload bytes of the dialect's longest binary command (§3.2: e-puck1 −w 35, e-puck2
    0x09 19): the firmware reads a binary command's payload blockingly, whatever the bytes."""

    @property
    def metres_per_step(self) -> float:
        """Distance a wheel travels per counted step."""
        return math.pi * self.wheel_diameter_m / self.steps_per_rev

    def clamp(self, speed: float) -> int:
        """Clamp a commanded speed (steps/s) to the firmware's limit, as an integer."""
        return int(max(-self.speed_limit, min(self.speed_limit, round(speed))))

    def quantise(self, speed: float) -> float:
        """Actual step rate the firmware produces for a (clamped) commanded speed (§4)."""
        v = abs(self.clamp(speed))
        if v == 0:
            return 0.0
        ticks = math.floor(self.step_clock_hz / v)
        return math.copysign(self.step_clock_hz / ticks, speed)


EPUCK1 = DialectSpec(name="epuck1", speed_limit=1000, ascii_counter_bits=16)
EPUCK2 = DialectSpec(
    name="epuck2",
    speed_limit=1100,
    ascii_counter_bits=32,
    step_clock_hz=50000.0,
    reset_replies=False,
    longest_binary_payload=19,
)
DIALECTS: dict[str, DialectSpec] = {EPUCK1.name: EPUCK1, EPUCK2.name: EPUCK2}

HW_VERSION_EPUCK1 = "HW version: FFF7"
"""Second V line of asercom 1.2.2 / Webots 1.5.3 on an e-puck1 HW 1.3 (EEPROM word 0xFFF7)."""

HELP_ASERCOM = (
    "\n",
    '"A"               Accelerometer\r\n',
    '"B,#"             Body led 0=off 1=on 2=inverse\r\n',
    '"b"               Battery value\r\n',
    '"C"               Selector position\r\n',
    '"D,#,#"           Set motor speed left,right\r\n',
    '"E"               Get motor speed left,right\r\n',
    '"F,#"             Front led 0=off 1=on 2=inverse\r\n',
    '"G"               IR receiver\r\n',
    '"g"               Gyro\r\n',
    '"H"               Help\r\n',
    '"I"               Get camera parameter\r\n',
    '"J,#,#,#,#,#,#"   Set camera parameter mode,width,heigth,zoom(1,4 or 8),x1,y1\r\n',
    '"K"               Calibrate proximity sensors\r\n',
    '"L,#,#"           Led number,0=off 1=on 2=inverse\r\n',
    '"M"               Floor sensors\r\n',
    '"N"               Proximity\r\n',
    '"O"               Light sensors\r\n',
    '"P,#,#"           Set motor position left,right\r\n',
    '"Q"               Get motor position left,right\r\n',
    '"R"               Reset e-puck\r\n',
    '"S"               Stop e-puck and turn off leds\r\n',
    '"T,#"             Play sound 1-5 else stop sound\r\n',
    '"t"               Temperature\r\n',
    '"U"               Get microphone amplitude\r\n',
    '"V"               Version of SerCom\r\n',
    '"W"               Write I2C (mod,reg,val)\r\n',
    '"Y"               Read I2C val=(mod,reg)\r\n',
)
HELP_BTCOM = (
    "\n",
    '"A"         Accelerometer\r\n',
    '"B,#"       Body led 0=off 1=on 2=inverse\r\n',
    '"C"         Selector position\r\n',
    '"D,#,#"     Set motor speed left,right\r\n',
    '"E"         Get motor speed left,right\r\n',
    '"F,#"       Front led 0=off 1=on 2=inverse\r\n',
    '"G"         IR receiver\r\n',
    '"H"\t     Help\r\n',
    '"I"         Get camera parameter\r\n',
    '"J,#,#,#,#" Set camera parameter mode,width,heigth,zoom(1,4 or 8)\r\n',
    '"K"         Calibrate proximity sensors\r\n',
    '"L,#,#"     Led number,0=off 1=on 2=inverse\r\n',
    '"N"         Proximity\r\n',
    '"O"         Light sensors\r\n',
    '"P,#,#"     Set motor position left,right\r\n',
    '"Q"         Get motor position left,right\r\n',
    '"R"         Reset e-puck\r\n',
    '"S"         Stop e-puck and turn off leds\r\n',
    '"T,#"       Play sound 1-5 else stop sound\r\n',
    '"U"         Get microphone amplitude\r\n',
    '"V"         Version of SerCom\r\n',
)

HELP_WEBOTS = (*HELP_BTCOM[:13], '"M"         Floor sensors\r\n', *HELP_BTCOM[13:19],
               *HELP_BTCOM[20:])
"""The Webots firmware's: BTcom's with M and without T."""
HELP_LINES = {"asercom": HELP_ASERCOM, "btcom": HELP_BTCOM, "webots": HELP_WEBOTS}
"""The lines of each firmware's ``H`` reply (its help text), as the firmware prints them."""
