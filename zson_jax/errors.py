"""One exception type for user mistakes: the command lines print its message on one line and exit 2."""

EARLY_INTERRUPT = "interrupted before the first update (nothing to checkpoint); rerun with resume=true"
HARD_EXIT = False  # set by distributed.initialize: a process of a group exits without the runtime's shutdown
# set where a failed checkpoint read or write left orbax's threads and coroutines behind: a command line then ends
# without the interpreter's teardown, where they would print their tracebacks after its one error line
ABANDONED_THREADS = False
_REAL_STDERR = None  # fd 2 as it was, while mute_stderr points fd 2 at /dev/null


def mute_stderr():
    """fd 2 to /dev/null, the real one kept for an error line, until unmute_stderr (or the command's end): while a
    checkpoint is written, a write that fails makes every other one in flight print a traceback from TensorStore's
    threads, before and after the failure reaches the caller."""
    import os
    import sys

    global _REAL_STDERR
    if _REAL_STDERR is None:
        sys.stderr.flush()
        _REAL_STDERR = os.dup(2)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)


def unmute_stderr():
    import os

    global _REAL_STDERR
    if _REAL_STDERR is not None:
        os.dup2(_REAL_STDERR, 2)
        os.close(_REAL_STDERR)
        _REAL_STDERR = None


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
        except OSError as e:
            import errno

            if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            where = f" writing {e.filename}" if e.filename else ""
            print(f"error: no space left on the device{where}; free some space, then run the command again "
                  f"(a training run or sweep: with resume=true, from its last checkpoint)", file=sys.stderr)
            return 1
        except UserError as e:
            if _REAL_STDERR is not None and argv is None:  # the command line's own stderr, muted since the fault
                import os

                os.write(_REAL_STDERR, f"error: {e}\n".encode())
                os._exit(2)
            unmute_stderr()
            print(f"error: {e}", file=sys.stderr)
            if HARD_EXIT or (ABANDONED_THREADS and argv is None):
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
