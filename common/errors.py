"""Error types shared by the core and the command-line shells.

The commands map them to exit statuses: bad input is 2, a model failure 3 (see
``plumbing.cliargs.EXIT_*``).
"""


class UserError(ValueError):
    """Bad user input (flag, config value, delay profile, file); message is one line."""


class ModelError(ArithmeticError):
    """The simulated model cannot go on (a singular pantograph pose); message is one line.

    Not bad input: a closed loop that drives the linkage into a singularity has diverged.
    """
