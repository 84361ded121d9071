"""The fleet's access control file: Zenoh's `access_control` section, written for a list of vessels.

- a vessel (its user name is its vessel id) publishes, deletes, subscribes and holds liveliness
  tokens only under its own `vessel/<id>/`; it may ask who is alive (`vessel/*/alive/*`, the
  duplicate check at start) and hear the answers, and hear that someone subscribes to vessel keys
  (so its publishers see a match), nothing more of the others;
- the shore station reads everything and is the only one that may send requests (queries) or
  answer them; it publishes only under `fleet/shore/`, so it cannot forge a vessel's samples;
- anything else is denied (default_permission deny), and the router counts what it refuses.
"""
from __future__ import annotations

import json
import re

from autopilot.fleet.presence import ALIVE_ALL

SHORE_USER = "shore"
_ID = re.compile(r"^[A-Za-z0-9_.-]+$")  # no key-expression wildcards or separators in an id
OWN = ["put", "delete", "declare_subscriber", "liveliness_token", "declare_liveliness_subscriber"]
SHORE = ["declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
         "declare_liveliness_subscriber", "liveliness_query"]
SHORE_KEYS = "fleet/shore/**"  # where the shore station itself may publish


def _rule(rule_id: str, messages: list[str], keys: list[str], flows=("ingress", "egress")) -> dict:
    return {"id": rule_id, "messages": messages, "flows": list(flows), "permission": "allow", "key_exprs": keys}


def fleet_acl(vessel_ids: list[str], shore_user: str = SHORE_USER, owner: dict[str, str] | None = None) -> dict:
    """owner: vessel id -> the user that publishes for it (default: the vessel id itself; a bridge or
    a benchmark's synthetic vessels may speak for several)."""
    owner = owner or {}
    for vessel_id in (*vessel_ids, shore_user, *owner.values()):
        if not _ID.match(vessel_id):
            raise ValueError(f"{vessel_id!r} cannot be a vessel id or user: letters, digits, '_', '.', '-' only")
    if len(set(vessel_ids)) != len(vessel_ids) or shore_user in vessel_ids:
        raise ValueError(f"vessel ids must be unique and differ from the shore user {shore_user!r}")
    rules = [_rule("shore", SHORE, ["**"]),
             # It reads every sample, but publishes only under its own keys: a shore station must
             # not be able to forge a vessel's sensor samples either.
             _rule("shore reads", ["put", "delete"], ["**"], flows=("egress",)),
             _rule("shore writes", ["put", "delete"], [SHORE_KEYS], flows=("ingress",)),
             # Who is alive: the question in, the tokens out; never a token of another's in.
             _rule("ask alive", ["liveliness_query"], [ALIVE_ALL], flows=("ingress",)),
             _rule("hear alive", ["liveliness_token"], [ALIVE_ALL], flows=("egress",)),
             # That someone (the shore) subscribes to vessel keys: without it a vessel's publishers never
             # see a match (Zenoh matches a declaration only within a rule key that includes it whole).
             _rule("hear subscribers", ["declare_subscriber"], ["vessel/**"], flows=("egress",))]
    subjects = [{"id": f"user {shore_user}", "usernames": [shore_user]}]
    policies = [{"rules": ["shore", "shore reads", "shore writes"], "subjects": [f"user {shore_user}"]}]
    users: dict[str, list[str]] = {}
    for vessel_id in vessel_ids:
        rules.append(_rule(f"own {vessel_id}", OWN, [f"vessel/{vessel_id}/**"]))
        users.setdefault(owner.get(vessel_id, vessel_id), []).append(vessel_id)
    for user, owned in users.items():
        subjects.append({"id": f"user {user}", "usernames": [user]})
        policies.append({"rules": [*(f"own {v}" for v in owned), "ask alive", "hear alive", "hear subscribers"],
                         "subjects": [f"user {user}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def acl_text(vessel_ids: list[str], shore_user: str = SHORE_USER) -> str:
    return json.dumps(fleet_acl(vessel_ids, shore_user), indent=2) + "\n"
