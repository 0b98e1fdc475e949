"""Sub-commands of the ``epuck-hil`` CLI: each module has ``add_parser(subparsers)`` and ``run(args)``."""
