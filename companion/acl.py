"""Who may say what on the swarm's Zenoh network: the ``access_control`` of Zenoh 1.x, made
from the swarm's name and size, with subjects keyed on the common name of each participant's
TLS certificate (so the network must be mutual TLS: ``flowswarm credentials`` makes the
certificates, ``tls/`` endpoints with ``--zenoh-tls-mutual`` carry them).

Every session that accepts links applies it (the router in a router topology, every peer in a
mesh) to what arrives on each link:

* vehicle ``k`` (common name ``vehicle-<k>``) may put only its own keys
  (``flowswarm/<swarm>/vehicle/<k>/**``: its state, its take-off point and its sensor's
  detections) and declare only
  its own liveliness token (``flowswarm/<swarm>/alive/<k>``);
* the ground side (``ground``) may put perception detections (``.../perception/**``);
* the simulator (``simulator``) may put every vehicle's detections (it simulates their sensors)
  and perception detections;
* everyone may subscribe to the swarm's keys, and the session forwards the swarm's keys to
  everyone;
* anything else, and any participant whose certificate names no subject, is denied.

A participant holding vehicle 3's certificate that publishes a state as vehicle 5 is dropped at
the first session it reaches: vehicle 5's peers never see it.
"""

from __future__ import annotations

from companion import wire

GROUND_CN = "ground"
SIMULATOR_CN = "simulator"
_ALL = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]


def vehicle_cn(k: int) -> str:
    """The certificate common name of vehicle ``k``."""
    return f"vehicle-{int(k)}"


def swarm_access_control(swarm: str, n_vehicles: int) -> dict:
    """The ``access_control`` configuration of a swarm of ``n_vehicles`` (ids 0..n-1)."""
    root = f"flowswarm/{wire.validate_swarm(swarm)}"
    rules = [
        {"id": "read", "messages": _READ, "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{root}/**"]},
        {"id": "deliver", "messages": _ALL, "flows": ["egress"], "permission": "allow",
         "key_exprs": [f"{root}/**"]},
        {"id": "perception", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{root}/perception/**"]},
        {"id": "sensors", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{root}/vehicle/*/detections"]},
    ]  # fmt: skip
    subjects = [
        {"id": GROUND_CN, "cert_common_names": [GROUND_CN]},
        {"id": SIMULATOR_CN, "cert_common_names": [SIMULATOR_CN]},
    ]
    policies = [
        {"id": "ground", "rules": ["read", "deliver", "perception"], "subjects": [GROUND_CN]},
        {"id": "simulator", "rules": ["read", "deliver", "perception", "sensors"],
         "subjects": [SIMULATOR_CN]},
    ]  # fmt: skip
    for k in range(int(n_vehicles)):
        cn = vehicle_cn(k)
        rules.append(
            {"id": f"own-{k}", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [f"{root}/vehicle/{k}/**"]}
        )  # fmt: skip
        rules.append(
            {"id": f"alive-{k}", "messages": ["liveliness_token"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [f"{root}/alive/{k}"]}
        )  # fmt: skip
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append(
            {"id": cn, "rules": ["read", "deliver", f"own-{k}", f"alive-{k}"], "subjects": [cn]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def add_security_arguments(ap) -> None:
    """The Zenoh security options of every flowswarm process (companion, simulator)."""
    ap.add_argument("--zenoh-tls-root-ca", help="PEM file: the CA of the swarm's certificates")
    ap.add_argument("--zenoh-tls-cert", help="PEM file: this participant's certificate")
    ap.add_argument("--zenoh-tls-key", help="PEM file: the private key of --zenoh-tls-cert")
    ap.add_argument(
        "--zenoh-tls-mutual", action="store_true", help="mutual TLS: present and require certs"
    )
    ap.add_argument(
        "--zenoh-access-control",
        action="store_true",
        help="apply the swarm's access control to what arrives on this process's Zenoh links (each "
        "vehicle may publish only its own keys; needs mutual TLS: subjects are the "
        "certificates' common names, made by flowswarm credentials)",
    )


def security_kwargs(args, swarm: str, n_vehicles: int) -> dict:
    """:class:`companion.bus.BusConfig` keywords from :func:`add_security_arguments`' options."""
    if args.zenoh_access_control and not args.zenoh_tls_mutual:
        raise ValueError("--zenoh-access-control needs --zenoh-tls-mutual (its subjects are "
                         "the certificates' names)")  # fmt: skip
    return {
        "tls_root_ca": args.zenoh_tls_root_ca,
        "tls_cert": args.zenoh_tls_cert,
        "tls_key": args.zenoh_tls_key,
        "tls_mutual": args.zenoh_tls_mutual,
        "access_control": (
            swarm_access_control(swarm, n_vehicles) if args.zenoh_access_control else None
        ),
    }
