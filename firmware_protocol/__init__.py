"""The e-puck's side: pure codec, dialect constants, the serial link and the simulated e-puck.

Importing this package registers the ``epucksim://`` pyserial URL handler.
"""

import serial

if "firmware_protocol.urlhandler" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("firmware_protocol.urlhandler")
