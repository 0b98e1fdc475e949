"""The e-puck's side: pure codec, dialect constants, the serial link and the simulated e-puck.

Importing this package registers the ``epucksim://`` pyserial URL handler. The padded stop
(:func:`padding`, :func:`emergency_stop_bytes`, :func:`send_emergency_stop`) is for any code
that must stop the robot, with or without a link.
"""

import serial

if "firmware_protocol.urlhandler" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("firmware_protocol.urlhandler")

from firmware_protocol.codec import emergency_stop_bytes, padding
from firmware_protocol.link import send_emergency_stop

__all__ = ["emergency_stop_bytes", "padding", "send_emergency_stop"]
