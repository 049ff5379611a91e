"""The HIL fleet runner: the real daemons against mock motor boards, over a real Zenoh router, in real time.

``run_fleet(cfg_source, options) -> FleetResult`` does, in order (docs/hil.md):

1. a run directory with a copy of the fleet file whose ``zenoh`` section points at a free 127.0.0.1 port (and
   whose ``duration_s`` is the run's), and a Zenoh client configuration for the daemons (``--zenoh-config``,
   as provisioning renders one per robot);
2. the router: ``onboard-router --listen tcp/127.0.0.1:PORT`` (an inline eclipse-zenoh router if that command
   is missing);
3. one mock STM32 per robot (``hil-mock stm32 --id N --link RUN/robotN.tty ...``), each writing its plant's
   true state to ``RUN/truthN.jsonl``;
4. one daemon per robot, started as ``systemd/onboard@.service`` starts it: the same command line
   (``onboard --role R --id N --config FLEET --zenoh-config FILE --serial DEV --log-format json``), stdin from
   /dev/null, stdout and stderr to a journal file, its own session, a ``NOTIFY_SOCKET`` (Type=notify: READY=1,
   STATUS=, WATCHDOG=1 are received and timed) and ``WATCHDOG_USEC`` (WatchdogSec=2s);
5. once every daemon reports READY (sd_notify, or its status on Zenoh), the start command
   ``<prefix>/cmd/start {"at_unix_s": now + failsafe.start_delay_s}``; a progress line while it runs;
6. at the end of the duration (the daemons stop by themselves at the fleet file's ``duration_s``), the stop
   command, then SIGTERM to the daemons (SIGKILL after systemd's TimeoutStopSec of 5 s), the mocks, the
   router;
7. the report: :func:`hil_mock.report.build_report` on the plants' true states (the mocks' traces,
   resampled on one time grid), plus ``robots`` (per robot: loop rate, lateness, overruns, neighbour ages,
   serial errors, CPU and memory), ``processes`` and ``mocks``.

The modules: ``options`` (FleetOptions, FleetResult, FleetError, the run's constants), ``processes`` (children
started as systemd starts the units, their scheduling and accounting, the host's load, the way down),
``notify`` (the sd_notify receiver), ``bus`` (the runner's operator session), ``rundir`` (the run's fleet
file and Zenoh configuration), ``truth`` (the plants' true states and η on one time grid), ``metrics`` (the
daemons' journals and recordings summarised) and ``runner`` (FleetRun, run_fleet).

The runner reads the daemons' status (``<prefix>/robot/*/status``, JSON at ~2 Hz) and publishes the fleet
commands with its own Zenoh session: it plays the operator's ground station. It imports nothing of the
daemon's shell.
"""

from __future__ import annotations

from hil_mock.fleet.bus import FleetBus
from hil_mock.fleet.metrics import read_journal, recording_stats
from hil_mock.fleet.notify import NotifyReceiver
from hil_mock.fleet.options import (
    CONTROLLER_COLUMNS,
    READY_TIMEOUT_S,
    ROUTER,
    STOP_TIMEOUT_S,
    TRUTH_HZ,
    WATCHDOG_USEC,
    FleetError,
    FleetOptions,
    FleetResult,
)
from hil_mock.fleet.processes import (
    DAEMON_RT_PRIORITY,
    EMULATOR_RT_PRIORITY,
    PROBE_RT_PRIORITY,
    STAND_IN_NICE,
    STAND_IN_RT_NICE,
    Child,
    ProcessStats,
    describe_exit,
    free_port,
    host_load,
    log_tail,
    realtime_permitted,
    stop_all,
)
from hil_mock.fleet.rundir import fleet_file_for_run, zenoh_client_config
from hil_mock.fleet.runner import FleetRun, run_fleet
from hil_mock.fleet.truth import read_truth, truth_trace

__all__ = [
    "CONTROLLER_COLUMNS",
    "DAEMON_RT_PRIORITY",
    "EMULATOR_RT_PRIORITY",
    "PROBE_RT_PRIORITY",
    "READY_TIMEOUT_S",
    "ROUTER",
    "STAND_IN_NICE",
    "STAND_IN_RT_NICE",
    "STOP_TIMEOUT_S",
    "TRUTH_HZ",
    "WATCHDOG_USEC",
    "Child",
    "FleetBus",
    "FleetError",
    "FleetOptions",
    "FleetResult",
    "FleetRun",
    "NotifyReceiver",
    "ProcessStats",
    "describe_exit",
    "fleet_file_for_run",
    "free_port",
    "host_load",
    "log_tail",
    "read_journal",
    "read_truth",
    "realtime_permitted",
    "recording_stats",
    "run_fleet",
    "stop_all",
    "truth_trace",
    "zenoh_client_config",
]
