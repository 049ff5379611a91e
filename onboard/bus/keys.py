"""The Zenoh key expressions of one fleet (docs/design.md §5.2; docs/daemon.md is the contract).

Prefix ``<zenoh.key_prefix>/<fleet name>`` (default ``formation/<name>``):

- ``<prefix>/robot/<id>/state``   binary state (onboard/wire.py), ~control rate
- ``<prefix>/robot/<id>/alive``   liveliness token
- ``<prefix>/robot/<id>/heartbeat`` the same binary state, every :data:`HEARTBEAT_EVERY`-th tick (~10 Hz):
  what the robots that only watch robot <id> (those it reads) subscribe to
- ``<prefix>/robot/<id>/status``  JSON, ~2 Hz (state machine state, counters, ages, formation errors)
- ``<prefix>/robot/<id>/health``  compact JSON, 10 Hz (η, ρ, lateness, neighbour ages: onboard/health.py)
- ``<prefix>/robot/<id>/halt``    JSON ``{"robot": id, "cause": str, "at_unix_s": float}``: robot <id> stopped
  for a fault of its own, or missed the start; under ``failsafe.stop_policy: fleet`` every robot stops
- ``<prefix>/cmd/start``          JSON ``{"at_unix_s": float}``
- ``<prefix>/cmd/stop``           JSON ``{}`` or ``{"reason": str}``
- ``<prefix>/cmd/estop``          JSON ``{}`` or ``{"reason": str}``
"""

from __future__ import annotations

from dataclasses import dataclass

_FORBIDDEN = set("*$?#/ ")
COMMANDS = ("start", "stop", "estop")
HEARTBEAT_HZ = 10.0
"""Rate of the heartbeat key: 5 samples in a 0.5 s neighbour timeout. Measured (two 100 Hz state streams
into one client session, 10 s): 2.0-2.2 % of a core for the full streams, 1.5-1.8 % with Zenoh's ingress
downsampling to 10 Hz (the receive work is in Zenoh's own threads), 0.1 % with no subscription: watching a
robot at the control rate would cost its watchers that much per stream, and its heartbeat costs a tenth."""


def _check_chunk(what: str, value: str) -> None:
    if not value or any(c in _FORBIDDEN for c in value):
        raise ValueError(
            f"{what} {value!r} cannot be part of a Zenoh key (empty, or contains one of * $ ? # / space)"
        )


@dataclass(frozen=True)
class Keys:
    prefix: str  # "<key_prefix>/<fleet name>"

    @staticmethod
    def for_fleet(key_prefix: str, fleet_name: str) -> Keys:
        for part in key_prefix.split("/"):
            _check_chunk("zenoh.key_prefix part", part)
        _check_chunk("fleet name", fleet_name)
        return Keys(f"{key_prefix}/{fleet_name}")

    def state(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/state"

    def heartbeat(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/heartbeat"

    def alive(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/alive"

    def status(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/status"

    def health(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/health"

    @property
    def health_all(self) -> str:
        return f"{self.prefix}/robot/*/health"

    @property
    def heartbeat_all(self) -> str:
        return f"{self.prefix}/robot/*/heartbeat"

    def halt(self, robot_id: int) -> str:
        return f"{self.prefix}/robot/{robot_id}/halt"

    @property
    def halt_all(self) -> str:
        return f"{self.prefix}/robot/*/halt"

    def cmd(self, name: str) -> str:
        return f"{self.prefix}/cmd/{name}"

    @property
    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/*"

    @property
    def status_all(self) -> str:
        return f"{self.prefix}/robot/*/status"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/robot/*/alive"

    def robot_id_of(self, key: str) -> int | None:
        """The robot id in ``<prefix>/robot/<id>/...``, or None."""
        head = f"{self.prefix}/robot/"
        if not key.startswith(head):
            return None
        part = key[len(head) :].split("/", 1)[0]
        return int(part) if part.isdigit() else None
