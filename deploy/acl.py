"""Zenoh configurations of the secured fleet: the router's (mutual TLS + access control) and the clients'.

The router's ``access_control`` section is rendered from the fleet file, default deny:

* robot N (certificate CN ``robot-N``) may publish (put, delete, liveliness token) only under
  ``<prefix>/robot/N/**``;
* everyone with a fleet certificate may subscribe (subscribers, liveliness subscribers and liveliness
  queries) to anything under ``<prefix>/**``, and is sent what is published there and the subscribers'
  declarations (a declared publisher only sends to subscribers it knows of);
* only the operator (CN ``operator``) may publish fleet commands, ``<prefix>/cmd/**``.

``<prefix>`` is ``<zenoh.key_prefix>/<fleet name>``. A denied put is dropped silently by the router: the
publisher sees no error, nobody receives it. A client without a certificate of the fleet CA does not get a
session at all (mutual TLS).

The output is plain JSON (valid JSON5), loadable with ``zenoh.Config.from_file``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from deploy.certs import OPERATOR_CN, robot_cn
from onboard.bus.config import client_config_data, tls_section
from onboard.bus.keys import Keys
from onboard.core.config import FleetConfig

PUBLISH = ["put", "delete", "liveliness_token"]
SUBSCRIBE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
# Egress to every client: the data, and the declarations of the subscribers it is for. A client's declared
# publisher only sends while it knows of a matching subscriber (zenoh's write-side filtering): without the
# subscribers' declarations reaching the publishers, nothing published through a publisher would flow.
DELIVER = ["put", "delete", "liveliness_token", "reply", "declare_subscriber"]
DEFAULT_ROUTER_LISTEN = ("tls/0.0.0.0:7447",)


def fleet_prefix(fleet: FleetConfig) -> str:
    """The prefix of every key of the fleet, ``<key_prefix>/<fleet name>`` (the daemon's bus Keys)."""
    return Keys.for_fleet(fleet.zenoh.key_prefix, fleet.name).prefix


def render_acl(fleet: FleetConfig) -> dict[str, Any]:
    """The router's ``access_control`` section for ``fleet`` (see the module docstring)."""
    prefix = fleet_prefix(fleet)
    everyone = [OPERATOR_CN] + [robot_cn(r.id) for r in fleet.robots]
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": SUBSCRIBE,
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "deliver",
            "permission": "allow",
            "flows": ["egress"],
            "messages": DELIVER,
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "commands",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put"],
            "key_exprs": [f"{prefix}/cmd/**"],
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "everyone", "cert_common_names": everyone}]
    subjects.append({"id": "operator", "cert_common_names": [OPERATOR_CN]})
    policies: list[dict[str, Any]] = [
        {"id": "everyone-subscribes", "rules": ["subscribe", "deliver"], "subjects": ["everyone"]},
        {"id": "operator-commands", "rules": ["commands"], "subjects": ["operator"]},
    ]
    for r in fleet.robots:
        name = robot_cn(r.id)
        rules.append(
            {
                "id": f"{name}-publishes",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": PUBLISH,
                "key_exprs": [f"{prefix}/robot/{r.id}/**"],
            }
        )
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": f"{name}-own-keys", "rules": [f"{name}-publishes"], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_config(
    fleet: FleetConfig,
    *,
    root_ca: str,
    certificate: str,
    private_key: str,
    listen: Sequence[str] = DEFAULT_ROUTER_LISTEN,
) -> dict[str, Any]:
    """The router's whole Zenoh configuration: router mode, TLS listeners with client authentication, ACL."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "delay": 0},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": tls_section(root_ca, certificate, private_key, side="listen"),
                "tx": {"lease": fleet.zenoh.lease_ms},
            },
        },
        "access_control": render_acl(fleet),
    }


def client_config(
    fleet: FleetConfig,
    *,
    connect: Sequence[str],
    root_ca: str,
    certificate: str,
    private_key: str,
) -> dict[str, Any]:
    """A robot's or the operator's Zenoh configuration: a client of the router over mutual TLS. The
    daemon's own configuration builder (onboard.bus.config.client_config_data) with the TLS files."""
    return client_config_data(
        fleet.zenoh,
        mode="client",
        connect=connect,
        listen=(),
        root_ca=root_ca,
        certificate=certificate,
        private_key=private_key,
    )


def dumps(config: dict[str, Any]) -> str:
    """Stable text of a configuration (sorted keys, two-space indent, final newline): comparable renders."""
    return json.dumps(config, indent=2, sort_keys=True) + "\n"


def write(config: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(config))
    return path
