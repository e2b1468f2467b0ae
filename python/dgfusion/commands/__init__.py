"""The sub-commands of ``dgfusion`` (:mod:`dgfusion.cli`), one module each.

A command module exposes ``configure_parser(parser)`` and ``run(args) -> int``: it
turns the arguments into a call of the library function of its pipeline stage and
prints what was done. Library modules hold no argument parsing; options that
several commands share are defined once in :mod:`dgfusion.commands.options`.
"""
