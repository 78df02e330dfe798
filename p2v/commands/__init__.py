"""The ``p2v`` subcommands, one module each (MNE's ``mne/commands`` pattern).

Each module has ``add_parser(subparsers)``, which adds its subcommand with every option, and ``run(args)``,
which calls one function of the job with explicit arguments (imported lazily, so ``p2v --help`` loads no
torch) and returns the exit status. :mod:`p2v.cli` only collects them; :mod:`.options` holds the options
several commands share.
"""

__all__ = []
