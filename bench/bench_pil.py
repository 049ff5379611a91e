"""CPU of one emulated motor board (``hil-mock stm32 --firmware``: the board shell and its QEMU) under a
daemon-like host: Hello, Config (watchdog 300 ms, Telemetry at 200 Hz), Arm, then torque commands at 100 Hz,
the Telemetry read back. Variants run interleaved in the same run, the first being the baseline:

- ``uart``: the host's bytes reach the firmware on USART1 (``--link-by uart``, the old route), the firmware's
  1 kHz SysTick (built with ``-DBRIDGE_TICK_EVERY_MS``);
- ``file``: the host's bytes appended to link.bin, read by the firmware by semihosting; the 1 kHz SysTick;
- ``fifo``: the same and the firmware's bytes leaving in one semihosting write per frame into FIFOs;
- ``tickless``: the same and the firmware as built by default (SysTick programmed for the next event);
- ``sample-before-ticks``: ``tickless`` with the back-EMF's Sample checked before the ticks, as it was
  (``-DBRIDGE_SAMPLE_BEFORE_TICKS``: a Telemetry instant then often got two Samples); ``samples``: the
  default build, to put after it: ``--variants sample-before-ticks,samples``;
- ``legacy-shell``: ``tickless`` with the board shell's loop as it was before its cuts
  (``HIL_QEMU_SHELL=legacy``: a socket read before every FIFO read, the firmware's frames CRC-checked as
  observed, a second UART pump per pass); ``shell``: ``tickless`` again (the shell as it is), to put after it:
  ``--variants legacy-shell,shell``.

For each: the percent of one core of the board shell and of QEMU (and of each of QEMU's threads) over
``--seconds`` after a warm-up, the Telemetry frames the host received per second, the MCU's watchdog trips,
and the ratios to the first variant. Prints numbers; never part of the tests.

    .venv/bin/python bench/bench_pil.py --seconds 10 --repeat 2
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

from hil_mock.control_socket import send_control
from hil_mock.firmware import SOURCE_DIR, build

_HOST = textwrap.dedent(
    """
    import os, sys, time, tty
    import firmware_protocol as fp
    fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    os.set_blocking(fd, False)
    enc, dec = fp.Encoder(), fp.Decoder()
    os.write(fd, enc.encode(fp.Hello(protocol_version=fp.PROTOCOL_VERSION, firmware_id=0,
                                     schema_hash=fp.SCHEMA_HASH)))
    time.sleep(0.3)
    os.write(fd, enc.encode(fp.Config(watchdog_ms=300, torque_limit_mnm=2000, telemetry_hz=int(sys.argv[4]))))
    time.sleep(0.1)
    os.write(fd, enc.encode(fp.Arm()))
    tlm = 0
    mark = time.monotonic()
    nxt = mark
    while True:
        nxt += 0.01
        if sys.argv[3] != '0':
            os.write(fd, enc.encode(fp.TorqueCommand(torque_mnm=(300, 300, 300, 300), enable=True)))
        try:
            tlm += sum(isinstance(m, fp.Telemetry) for m in dec.feed(os.read(fd, 4096)))
        except BlockingIOError:
            pass
        if os.path.exists(sys.argv[2]):
            print(tlm, flush=True)
            os.unlink(sys.argv[2])
        time.sleep(max(0.0, nxt - time.monotonic()))
    """
)

VARIANTS: dict[str, tuple[str, list[str], dict[str, str]]] = {
    "uart": ("tick", ["--link-by", "uart", "--tx-by", "uart"], {}),
    "file": ("tick", ["--tx-by", "uart"], {}),
    "fifo": ("tick", [], {}),
    "tickless": ("default", [], {}),
    "legacy-shell": ("default", [], {"HIL_QEMU_SHELL": "legacy"}),
    "shell": ("default", [], {}),
    "sample-before-ticks": ("sample-before-ticks", [], {}),
    "samples": ("default", [], {}),
}

BUILDS = {"tick": "-DBRIDGE_TICK_EVERY_MS", "sample-before-ticks": "-DBRIDGE_SAMPLE_BEFORE_TICKS"}


def _build_variant(name: str) -> Path:
    """The qemu board built with ``BUILDS[name]`` (e.g. its 1 kHz SysTick kept), beside the default build."""
    out = build("qemu").parent.parent / f"bench-qemu-{name}"
    r = subprocess.run(
        [
            "make",
            "-s",
            "-C",
            str(SOURCE_DIR),
            "BOARD=qemu",
            f"OUT={out}",
            f"EXTRA_CFLAGS={BUILDS[name]}",
        ],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        sys.exit(f"make BOARD=qemu EXTRA_CFLAGS={BUILDS[name]}: {r.stderr.strip()[-500:]}")
    return out / "firmware.elf"


Ticks = int | None


def _ticks(path: str, which: tuple[int, ...] = (11, 12)) -> int | None:
    """User + system clock ticks of a process or thread (``which``: (11,) user only, (12,) system only)."""
    try:
        with open(path, encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return sum(int(fields[i]) for i in which)


def _threads(pid: int) -> dict[str, int]:
    out: dict[str, int] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        t = _ticks(f"/proc/{pid}/task/{tid}/stat")
        if t is not None:
            out[tid] = t
    return out


def measure(
    elf: Path,
    seconds: float,
    warmup_s: float,
    flags: list[str],
    commands: bool = True,
    telemetry_hz: int = 200,
    env: dict[str, str] | None = None,
) -> dict[str, float]:
    hz = os.sysconf("SC_CLK_TCK")
    elf = elf.resolve()
    with tempfile.TemporaryDirectory(prefix="bench-pil-") as tmp:
        ctl, flag = f"{tmp}/board.sock", f"{tmp}/flag"
        board = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "hil_mock.cli",
                "stm32",
                "--firmware",
                str(elf),
                "--id",
                "1",
                "--control",
                ctl,
                *flags,
            ],
            stdout=subprocess.PIPE,
            stderr=open(f"{tmp}/board.log", "w"),  # noqa: SIM115 (closed with the process)
            text=True,
            env={**os.environ, "HIL_QEMU_SHELL": "", **(env or {})},
        )
        assert board.stdout is not None
        dev = board.stdout.readline().strip()
        script = Path(tmp) / "host.py"
        script.write_text(_HOST)
        host = subprocess.Popen(
            [sys.executable, str(script), dev, flag, str(int(commands)), str(telemetry_hz)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert host.stdout is not None
        try:
            time.sleep(warmup_s)
            st = send_control(ctl, {"status": True})
            qpid = st["qemu_pid"]
            if not st["armed"]:
                print(f"  (not armed after the warm-up: faults {st['faults']})")

            def snap() -> tuple[float, Ticks, Ticks, dict[str, int], int, dict[str, Any], Ticks]:
                Path(flag).touch()
                tlm = int(host.stdout.readline())  # type: ignore[union-attr]
                return (
                    time.monotonic(),
                    _ticks(f"/proc/{board.pid}/stat"),
                    _ticks(f"/proc/{qpid}/stat"),
                    _threads(qpid),
                    tlm,
                    send_control(ctl, {"status": True}),
                    _ticks(f"/proc/{board.pid}/stat", (12,)),
                )

            t0, b0, q0, th0, n0, st0, s0 = snap()
            time.sleep(seconds)
            t1, b1, q1, th1, n1, end, s1 = snap()
        finally:
            host.kill()
            host.wait()
            board.terminate()
            board.wait(10)
    wall = t1 - t0
    res = {
        "shell_pct": 100.0 * ((b1 or 0) - (b0 or 0)) / hz / wall,
        "  of which system pct": 100.0 * ((s1 or 0) - (s0 or 0)) / hz / wall,
        "qemu_pct": 100.0 * ((q1 or 0) - (q0 or 0)) / hz / wall,
        "telemetry_hz": (n1 - n0) / wall,
        "watchdog_trips": float((end.get("mcu_stats") or {}).get("watchdog_trips", -1)),
    }
    res["armed_at_end"] = float(bool(end["armed"]))
    for key in ("passes", "samples", "drives", "telemetry"):  # the board's loop wake-ups, bridge frames
        res[f"board {key} per s"] = (end["board"].get(key, 0) - st0["board"].get(key, 0)) / wall
    for k, tid in enumerate(sorted(th1, key=int)):  # QEMU's main loop, its RCU thread, the vCPU
        res[f"  qemu thread {k} pct"] = 100.0 * (th1[tid] - th0.get(tid, 0)) / hz / wall
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument(
        "--variants", default="uart,file,fifo,tickless", help="comma-separated, the first is the baseline"
    )
    a = ap.parse_args()
    names = a.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        sys.exit(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}")
    needed = {VARIANTS[n][0] for n in names} - {"default"}
    elfs = {"default": build("qemu"), **{b: _build_variant(b) for b in needed}}
    with open("/proc/loadavg", encoding="ascii") as f:
        print(f"load average at start: {f.read().split()[:3]}; {os.cpu_count()} cores")
    results: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    for _ in range(a.repeat):
        for n in names:  # interleaved: the host's load hits every variant alike
            elf, flags, env = VARIANTS[n]
            results[n].append(measure(elfs[elf], a.seconds, a.warmup, flags, env=env))
    base = results[names[0]]
    for n in names:
        print(f"{n}:")
        for key in results[n][0]:
            vals = [r.get(key, 0.0) for r in results[n]]
            mean = sum(vals) / len(vals)
            bvals = [r.get(key, 0.0) for r in base]
            bmean = sum(bvals) / len(bvals)
            ratio = f" (x{mean / bmean:.2f} of {names[0]})" if bmean > 0 and n != names[0] else ""
            print(f"  {key}: {' '.join(f'{v:.1f}' for v in vals)} mean {mean:.1f}{ratio}")


if __name__ == "__main__":
    main()
