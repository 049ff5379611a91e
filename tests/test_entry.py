"""onboard.entry: console scripts leave with main's exit code, flushed, without interpreter finalization."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from onboard.entry import exit_code_of


def _run(body: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    code = "import sys\nfrom onboard.entry import run\n" + textwrap.dedent(body)
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s, check=False
    )


@pytest.mark.parametrize(
    ("arg", "code"), [(None, 0), (0, 0), (2, 2), ("usage: bad option", 1)], ids=["none", "0", "2", "str"]
)
def test_exit_code_of_system_exit(arg: object, code: int) -> None:
    assert exit_code_of(SystemExit(arg)) == code


def test_main_exit_code_is_the_process_exit_code() -> None:
    assert _run("run(lambda: 3)").returncode == 3
    assert _run("run(lambda: 0)").returncode == 0


def test_system_exit_keyboard_interrupt_and_crash() -> None:
    r = _run("def main():\n    sys.exit('onboard: error: no such robot')\nrun(main)")
    assert (r.returncode, r.stderr.strip()) == (1, "onboard: error: no such robot")
    r = _run("def main():\n    raise KeyboardInterrupt\nrun(main)")
    assert r.returncode == 130
    r = _run("def main():\n    raise ValueError('boom')\nrun(main)")
    assert r.returncode == 1
    assert "Traceback" in r.stderr and "ValueError: boom" in r.stderr


def test_buffered_output_is_flushed_and_finalization_skipped() -> None:
    r = _run(
        """
        import atexit
        atexit.register(lambda: print("finalized"))
        def main():
            print("partial line", end="")  # block-buffered on a pipe
            sys.stderr.write("err")
            return 0
        run(main)
        """
    )
    assert (r.returncode, r.stdout, r.stderr) == (0, "partial line", "err")


def test_exits_while_zenoh_threads_still_deliver_samples() -> None:
    """A callback subscriber kept busy up to the end: the interpreter's own exit waits on it forever
    (docs/facts.md §1); run() leaves at once with main's code."""
    r = _run(
        """
        import threading, time, zenoh
        c = zenoh.Config()
        c.insert_json5("mode", '"peer"')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        s = zenoh.open(c)
        got = []
        sub = s.declare_subscriber("t/**", lambda sample: got.append(1))
        pub = s.declare_publisher("t/x")
        def spam():
            while True:
                pub.put(b"x")
        threading.Thread(target=spam, daemon=True).start()
        time.sleep(0.3)
        run(lambda: 0 if got else 5)
        """,
        timeout_s=60.0,
    )
    assert r.returncode == 0, r.stderr[-2000:]
