"""Sub-commands of ``epuck-hil``: each module has ``add_parser(subparsers)`` and ``run(args)``."""
