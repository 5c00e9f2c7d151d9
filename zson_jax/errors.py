"""One exception type for user mistakes: the command lines print its message on one line and exit 2."""


class UserError(Exception):
    """Bad input from the user (unknown class, malformed file, wrong config value, ...)."""


def cli(main):
    """Decorate a command line's main(argv) -> int: a UserError becomes one `error:` line and exit 2."""
    import functools
    import sys

    @functools.wraps(main)
    def wrapped(argv=None) -> int:
        try:
            return main(sys.argv[1:] if argv is None else argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    return wrapped


def closest(name: str, options, n: int = 3) -> str:
    """' (did you mean: a, b?)' for a misspelt name, or '' when nothing is close."""
    import difflib

    near = difflib.get_close_matches(name, list(options), n=n, cutoff=0.5)
    return f" (did you mean: {', '.join(near)}?)" if near else ""
