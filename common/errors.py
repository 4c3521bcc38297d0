"""Error types shared by the core and the command-line shells."""


class UserError(ValueError):
    """Bad user input (flag, config value, delay profile, file); message is one line."""
