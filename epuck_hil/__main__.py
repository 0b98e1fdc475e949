"""Allow ``python -m epuck_hil`` (SIGINT even during the imports exits 130, no traceback)."""

import sys

try:
    from epuck_hil.cli import main

    code = main()
except KeyboardInterrupt:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.stderr.write("epuck-hil: interrupted\n")
    code = 130
sys.exit(code)
