"""The one exception type that the CLI turns into a single readable line and exit code 2."""


class InputError(Exception):
    """Bad input from the user: a broken file, an unknown name, an empty scan."""
