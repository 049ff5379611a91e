"""The fleet run's options and result, and the errors of bringing a fleet up (docs/hil.md)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from hil_mock.report import Trace

STOP_TIMEOUT_S = 5.0  # systemd's TimeoutStopSec of onboard@.service
WATCHDOG_USEC = 2_000_000  # WatchdogSec=2s
RESTART_SEC_S = 2.0  # RestartSec=2s (Restart=on-failure)
READY_TIMEOUT_S = 90.0  # TimeoutStartSec
TRUTH_HZ = 100.0
CONTROLLER_COLUMNS = ("S_x", "S_y", "xi_x", "xi_y", "delta_hat_x", "delta_hat_y", "u_x", "u_y")
"""The followers' controller quantities the fleet trace takes from the daemons' recordings."""


class FleetError(RuntimeError):
    """The fleet could not be brought up (a process died, nothing became ready, ...)."""


ROUTER = -1
"""The id in ``FleetOptions.kill`` that stands for the Zenoh router (``hil-mock fleet --kill router@S``)."""


@dataclass
class FleetOptions:
    """duration_s: seconds after the start (default the fleet file's). run_dir: where everything goes (default
    a temporary directory, removed afterwards unless ``keep``). record_dir: also record every tick of every
    daemon (``--record``) and keep the mocks' traces there. kill: (robot id, t after the start) pairs:
    SIGKILL that robot's daemon then (fault injection); the id :data:`ROUTER` kills the Zenoh router.
    faults: (robot id, t after the start, command) triples: send that control command (hil_mock.stm32 fault
    switches, docs/hil.md) to the robot's mock then. mock_args: extra ``hil-mock stm32`` arguments per robot
    id. freeze: (robot id, t, seconds): SIGSTOP the daemon then, SIGCONT it that long after. router_restart:
    times to restart the router (SIGTERM, then started again on its port). start_again: times to send the
    operator's start command again (a clearable stop runs again). restart: supervise the daemons as
    systemd/onboard@.service does: a daemon silent for WatchdogSec gets SIGABRT, and one that died of a
    signal or a non-zero exit is started again RestartSec later (Restart=on-failure); without it a dead
    daemon stays dead. clock_step: (robot id, t, seconds): step that daemon's wall clock then (libfaketime;
    its monotonic clock does not move). Whatever dies, the run goes on to its end and the report says what
    happened."""

    duration_s: float | None = None
    run_dir: Path | None = None
    record_dir: Path | None = None
    keep: bool = False
    ready_timeout_s: float = 60.0
    start_delay_s: float | None = None
    kill: tuple[tuple[int, float], ...] = ()
    faults: tuple[tuple[int, float, dict[str, Any]], ...] = ()  # (robot id, t after the start, mock command)
    mock_args: dict[int, list[str]] = field(default_factory=dict)
    freeze: tuple[tuple[int, float, float], ...] = ()  # (robot id, t after the start, seconds)
    router_restart: tuple[float, ...] = ()
    start_again: tuple[float, ...] = ()
    restart: bool = False
    clock_step: tuple[tuple[int, float, float], ...] = ()  # (robot id, t after the start, step in s)
    realtime: Literal["auto", "on", "off"] = "auto"
    # the router with the daemons in real time: SCHED_FIFO 48 as the emulated boards, or nice -10 (a CFS
    # process, as it was) (docs/hil.md, "Scheduling of the processes")
    router_scheduling: Literal["nice", "fifo"] = "fifo"
    progress: Callable[[str], None] | None = None
    stop_event: threading.Event | None = None  # set it (e.g. from a signal handler) to end the run early
    foxglove_port: int | None = None  # serve the live view (onboard.ground, docs/live-view.md) on this port


@dataclass
class FleetResult:
    report: dict[str, Any]
    trace: Trace
    run_dir: Path
    exit_code: int
    failures: tuple[str, ...] = ()  # one paragraph per process that did not exit cleanly (log tail included)
