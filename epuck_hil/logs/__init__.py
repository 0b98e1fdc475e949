"""MCAP logs: the format the writer and readers share, the recorder, the reader, salvage of a killed
log, and replay onto the bus or a robot."""
