"""The run directory's files: the run's copy of the fleet file and the daemons' Zenoh client configuration."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from onboard.bus.config import client_config_data
from onboard.core.config import FleetConfig, fleet_to_data
from onboard.fleetfile import load_fleet

# ------------------------------------------------------------------------------------------------ files


def fleet_file_for_run(cfg: FleetConfig, endpoint: str, duration_s: float, path: Path) -> FleetConfig:
    """Write the run's copy of the fleet file (zenoh endpoints, duration) and return it as loaded back."""
    data = fleet_to_data(cfg)
    z = dict(data.get("zenoh") or {})
    z.update({"mode": "client", "connect": [endpoint], "router_listen": [endpoint], "listen": []})
    data["zenoh"] = z
    data["duration_s"] = duration_s
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return load_fleet(path)


def zenoh_client_config(cfg: FleetConfig, endpoint: str, best_effort: str | None = None) -> dict[str, Any]:
    """The daemons' ``--zenoh-config``, for this run's router: the configuration deploy renders for a
    robot (onboard.bus.config.client_config_data), without TLS; ``best_effort``: a second (UDP) link for
    the best-effort states."""
    return client_config_data(
        cfg.zenoh, mode="client", connect=[endpoint], listen=(), best_effort=best_effort
    )
