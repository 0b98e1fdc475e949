"""pyserial URL handlers (``protocol_<scheme>.py``) for the simulated e-puck."""
