"""Zenoh session configuration for an agent or the ground station, from the fleet config.

The fleet's Zenoh file (configs/zenoh-*.json5) sets the mode and transport; on top of it this
adds the node's own listen endpoints, connects to every other node the fleet lists, and with a
certificate folder switches on mTLS and the access control that lets only the ground station's
certificate publish goal sets and fleet commands. The access control is built here from the fleet
config (fleet name, ground-station id): no shipped file names a fleet. A Zenoh file that brings
access control of its own must keep robots off this fleet's ground-station keys, or the node
refuses to start. No zenoh import at module level: `fleet --help` and the wire tests stay light.
"""

from __future__ import annotations

import json
import re
import stat

from agent.certs import CA_CERT, cert_paths
from agent.config import ConfigError, FleetConfig
from fleet import wire

# Used when the fleet config names no Zenoh file: peers on loopback, as configs/zenoh-loopback.json5.
DEFAULT_ZENOH = {
    "mode": "peer",
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}, "delay": 100},
    "transport": {"shared_memory": {"enabled": False}},
}


def access_control(cfg: FleetConfig) -> dict:
    """Ingress rules for every receiving node: goal sets and fleet commands are accepted from the
    ground station's certificate only.

    As Zenoh 1.10 applies them (checked on loopback): a peer is judged by the subjects that name
    its certificate, and the subject without attributes ("anyone") catches the peers no other
    subject names. So the ground station, named, escapes the deny rule, and every other
    certificate (robots, an intruder) falls under it. Rules per robot (each only under its own
    id) were tried and dropped: they also dropped rightful messages and liveliness tokens that
    reached a node over another peer's link.
    """
    gs_keys = [wire.goals_key(cfg.fleet), wire.command_key(cfg.fleet)]
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [{"id": "gs-keys", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
                   "key_exprs": gs_keys}],
        "subjects": [{"id": "anyone"}, {"id": "ground-station", "cert_common_names": [cfg.ground_station]}],
        "policies": [{"rules": ["gs-keys"], "subjects": ["anyone"]}],
    }


def protects(acl: dict, cfg: FleetConfig) -> bool:
    """Whether an access-control block keeps every certificate but the ground station's from putting
    on this fleet's goal-set and command keys: a deny rule (ingress, put) over both keys applied to
    the subject without attributes (which catches every peer no other subject names), or a
    default deny that no rule opens for that subject. The block this module builds passes."""
    import zenoh

    if not isinstance(acl, dict) or not acl.get("enabled"):
        return False
    keys = [zenoh.KeyExpr(wire.goals_key(cfg.fleet)), zenoh.KeyExpr(wire.command_key(cfg.fleet))]
    rules = {r.get("id"): r for r in acl.get("rules") or [] if isinstance(r, dict)}
    catch_all = {s.get("id") for s in acl.get("subjects") or []  # Zenoh lists unset attributes as null
                 if isinstance(s, dict) and not any(v for k, v in s.items() if k != "id")}

    def covers(rule: dict) -> bool:
        try:
            exprs = [zenoh.KeyExpr(e) for e in rule.get("key_exprs") or []]
        except Exception:
            return False
        return ("ingress" in (rule.get("flows") or ["ingress", "egress"])
                and "put" in (rule.get("messages") or ["put"])
                and all(any(e.includes(k) for e in exprs) for k in keys))

    applied = [rules[r] for p in acl.get("policies") or [] if isinstance(p, dict)
               and catch_all & set(p.get("subjects") or []) for r in p.get("rules") or [] if r in rules]
    if any(r.get("permission") == "deny" and covers(r) for r in applied):
        return True
    opened = any(r.get("permission") == "allow" and any(
        zenoh.KeyExpr(e).intersects(k) for e in r.get("key_exprs") or [] for k in keys) for r in applied)
    return acl.get("default_permission") == "deny" and not opened


SECURE_PROTOCOLS = ("tls", "quic")


def zenoh_config(cfg: FleetConfig, node: str, listen: tuple[str, ...] | None = None):
    """The zenoh.Config of `node` (a robot id or the ground station id)."""
    import zenoh

    own = cfg.robot(node).zenoh if node in cfg.robot_ids else None
    path = own or cfg.zenoh
    try:
        if path is not None:
            if not path.is_file():
                where = f" (named in {cfg.path}; relative paths are relative to that file)" if cfg.path else ""
                raise ConfigError(f"no such Zenoh config file: {path}{where}")
            zc = zenoh.Config.from_file(str(path))
        else:
            zc = zenoh.Config.from_json5(json.dumps(DEFAULT_ZENOH))
        none_asked = listen is not None and not listen
        if listen is None:
            listen = cfg.ground_station_listen if node == cfg.ground_station else cfg.robot(node).listen
        if listen or (none_asked and cfg.certs is not None):
            # No listen endpoint asked for (an observer beside a running ground station): none, rather
            # than Zenoh's default tcp/[::]:0, which a TLS-only transport refuses.
            zc.insert_json5("listen/endpoints", json.dumps(list(listen)))
        connect = cfg.endpoints(exclude=node)
        if connect:
            zc.insert_json5("connect/endpoints", json.dumps(connect))
        if cfg.certs is not None:
            cert, key = cert_paths(cfg.certs, node)
            for p in (cfg.certs / CA_CERT, cert, key):
                if not p.exists():
                    raise ConfigError(f"missing {p}: create the fleet's certificates with `fleet certs init`")
            mode = stat.S_IMODE(key.stat().st_mode)
            if mode & 0o077:  # as ssh: a private key others can read is no proof of who holds it
                raise ConfigError(f"{key} is readable by others (mode {mode:o}): chmod 600 {key}")
            tls = {k: v for k, v in (_get(zc, "transport/link/tls") or {}).items() if v is not None}
            tls.update({"root_ca_certificate": str(cfg.certs / CA_CERT), "enable_mtls": True,
                        "listen_certificate": str(cert), "listen_private_key": str(key),
                        "connect_certificate": str(cert), "connect_private_key": str(key)})
            zc.insert_json5("transport/link/tls", json.dumps(tls))
            plain = [e for e in list(listen or ()) + connect if e.partition("/")[0] not in SECURE_PROTOCOLS]
            if plain:
                raise ConfigError(f"the fleet config has certs, but {node} would use {plain[0]}, which is not TLS: "
                                  "give every listen endpoint as tls/host:port")
            acl = _get(zc, "access_control") or {}
            if not acl.get("enabled"):
                zc.insert_json5("access_control", json.dumps(access_control(cfg)))
            elif not protects(acl, cfg):
                raise ConfigError(f"the access control in {path} does not keep robots off fleet {cfg.fleet}'s "
                                  f"ground-station keys ({wire.ground_station_keys(cfg.fleet)}): remove it (the "
                                  "agent builds one from the fleet config) or deny them to every certificate but "
                                  f"{cfg.ground_station!r}")
    except ConfigError:
        raise
    except Exception as exc:  # zenoh raises ZError for a bad file or key
        raise ConfigError(f"bad Zenoh configuration ({path or 'built-in'}): {exc}") from None
    return zc


def zenoh_error(exc: BaseException) -> str:
    """A ZError's message without the Rust source locations it carries."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc))
    return " ".join(text.split()).strip(" .[]") or type(exc).__name__


def _get(zc, key: str):
    try:
        return json.loads(zc.get_json(key))
    except Exception:
        return None
