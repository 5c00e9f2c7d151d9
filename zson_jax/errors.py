"""One exception type for user mistakes: the command lines print its message on one line and exit 2."""

EARLY_INTERRUPT = "interrupted before the first update (nothing to checkpoint); rerun with resume=true"
HARD_EXIT = False  # set by distributed.initialize: a process of a group exits without the runtime's shutdown


class UserError(Exception):
    """Bad input from the user (unknown class, malformed file, wrong config value, ...)."""


HELP_FLAGS = ("-h", "--help", "help")


class HelpRequested(Exception):
    """`--help` among a command's arguments: `text` (its keys, as config.help_text lists them) is printed
    after the command module's own description, and the command exits 0."""

    def __init__(self, text: str):
        super().__init__(text)
        self.text = text


def cli(main):
    """Decorate a command line's main(argv) -> int: a UserError becomes one `error:` line and exit 2."""
    import functools
    import sys

    @functools.wraps(main)
    def wrapped(argv=None) -> int:
        try:
            return main(sys.argv[1:] if argv is None else argv)
        except HelpRequested as h:
            doc = (sys.modules[main.__module__].__doc__ or "").strip().split("\n\n")[0]
            print(f"{doc}\n\n{h.text}")
            return 0
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            if HARD_EXIT:
                import os

                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(2)
            return 2

    return wrapped


def exit_on_sigint(message: str):
    """From now until another handler replaces it, Ctrl-C prints `message` and exits 130 at once. A handler
    that exits, not a KeyboardInterrupt: the exception is lost when it lands in a garbage-collection
    callback (jax registers one; Python prints "Exception ignored" and the program runs on; a fresh
    clone's CI hit this), and interpreter teardown can crash while XLA threads are interrupted mid-compile."""
    import os
    import signal
    import sys

    def handler(*_):
        print(message, file=sys.stderr)
        sys.stderr.flush()
        os._exit(130)

    signal.signal(signal.SIGINT, handler)


def closest(name: str, options, n: int = 3) -> str:
    """' (did you mean: a, b?)' for a misspelt name, or '' when nothing is close."""
    import difflib

    near = difflib.get_close_matches(name, list(options), n=n, cutoff=0.5)
    return f" (did you mean: {', '.join(near)}?)" if near else ""
