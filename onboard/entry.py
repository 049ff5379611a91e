"""Console-script entry points: run a ``main()`` and leave without the interpreter's finalization.

Why. Every program here that holds a Zenoh session (``onboard``, ``onboard-router``, ``onboard-ctl``,
``hil-mock fleet``) has Rust threads, Zenoh's runtime, that call into Python: to deliver a sample to a
callback, and to drop a callback (a reference count) once its subscriber is gone, which may happen some time
after ``undeclare()`` or ``session.close()`` returned. On CPython before 3.14, a foreign thread that asks for
the GIL after finalization has begun is ended with ``pthread_exit``; the forced unwind through Rust frames
aborts the process (glibc prints ``FATAL: exception not rethrown``, the exit status is SIGABRT). CPython 3.14
hangs such threads instead (python/cpython gh-87135); PyO3 documents the same hazard.

Seen here: in about one ``hil-mock fleet`` run in twenty, a daemon that had zeroed its torques, closed its
session and logged ``stopped`` with ``exit_code 0`` died with SIGABRT (-6) a few milliseconds later. That is a
failed unit for systemd (``Restart=on-failure`` would restart a robot that stopped correctly) and a failed
fleet run in CI.

What. The ``main()``s close their Zenoh sessions, join their own threads and close their files before they
return; :func:`run` then flushes the standard streams and ends the process with ``os._exit`` with main's exit
code, so there is no finalization for a Zenoh thread to race with. ``main()`` itself stays an ordinary
function returning an int, so the tests call it in-process.
"""

from __future__ import annotations

import contextlib
import os
import sys
import traceback
from collections.abc import Callable
from typing import NoReturn

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports Ctrl-C


def exit_code_of(e: SystemExit) -> int:
    """The process exit status ``sys.exit(arg)`` stands for: None is 0, an int is itself, else 1 (printed)."""
    code = e.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)  # sys.exit("message") prints the message and exits 1
    return 1


def flush_standard_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # closed, or a reader that went away (EPIPE)
            stream.flush()


def run(main: Callable[[], int]) -> NoReturn:
    """Call ``main()``, then end the process with its exit code without interpreter finalization.

    ``SystemExit`` (argparse's usage errors, ``sys.exit``) gives its code, Ctrl-C 130, and an unexpected
    exception its traceback on stderr and exit code 1, as the interpreter would print them.
    """
    try:
        code = main()
    except SystemExit as e:
        code = exit_code_of(e)
    except KeyboardInterrupt:
        code = EXIT_INTERRUPTED
    except BaseException:
        traceback.print_exc()
        code = 1
    flush_standard_streams()
    os._exit(code if 0 <= code <= 255 else 1)
