"""The secure hub's access control, generated from the graph: who may say what, and hear whom.

Input: the run name and each agent's in-neighbour list (plain lists; this module knows no model).
Output: a Zenoh 1.x `access_control` section (default deny) for the router hub of bus/session.py,
whose subjects are the certificate common names of `maic keys` (world, learner, supervisor,
observer, agent-<i>). Seen from the hub, a client's messages arrive on **ingress** and what the hub
forwards to it leaves on **egress**, so

  - saying something = `put` (or `liveliness_token`, `declare_queryable`, `reply`, `query`) ingress
    on the speaker's own keys only;
  - hearing something = `declare_subscriber` ingress (the wish) and `put` egress (the data) on the
    keys the listener may hear: a subscription wider than those (maic/<run>/**) is not declared
    onwards, and each sample is checked on its way out, so the session receives nothing else;
  - `declare_subscriber` / `declare_queryable` egress on maic/<run>/** lets a publisher or querier
    learn where its listeners are (without it a publisher that connected first reaches nobody);
    it carries key expressions, never data.

Agent i: puts on maic/<run>/agent/<i>/** (msg, consensus, result, trace) and its trajectory key;
hears the world, the learner's weights and status and the msg/consensus keys of its in-neighbours;
queries the weights. World: puts on world/**; hears every agent's result and the learner's status.
Learner: puts weights and status (also as replies to queries); hears world/** and the trajectories.
Observer: hears everything of the run, liveliness included, says nothing and holds no token.
Everyone but the observer holds its own liveliness token and watches everyone's.
"""
from __future__ import annotations

from typing import Sequence

ALIVE_WATCH = ["declare_liveliness_subscriber", "liveliness_query"]


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": sorted(set(key_exprs))}


def _hear(rid: str, key_exprs: list[str]) -> list[dict]:
    return [_rule(f"{rid}-sub", ["declare_subscriber"], "ingress", key_exprs), _rule(f"{rid}-data", ["put"], "egress", key_exprs)]


def _say(rid: str, key_exprs: list[str]) -> list[dict]:
    return [_rule(f"{rid}-put", ["put"], "ingress", key_exprs)]


def _alive(base: str, rid: str, token: str | None) -> list[dict]:
    """Watch every liveliness token of the run; hold `token` (None: hold none)."""
    out = [_rule(f"{rid}-alive-watch", ALIVE_WATCH, "ingress", [f"{base}/alive/**"]),
           _rule(f"{rid}-alive-see", ["liveliness_token", "reply"], "egress", [f"{base}/alive/**"])]
    if token is not None:
        out.append(_rule(f"{rid}-alive-own", ["liveliness_token"], "ingress", [token]))
    return out


def _discover(base: str, rid: str) -> list[dict]:
    return [_rule(f"{rid}-discover", ["declare_subscriber", "declare_queryable"], "egress", [f"{base}/**"])]


def _ask(rid: str, key_exprs: list[str]) -> list[dict]:
    """Query `key_exprs` (a queryable elsewhere) and get its replies."""
    return [_rule(f"{rid}-query", ["query"], "ingress", key_exprs), _rule(f"{rid}-reply", ["reply"], "egress", key_exprs)]


def _answer(rid: str, key_exprs: list[str]) -> list[dict]:
    """Serve queryables on `key_exprs`: declare them, receive the queries, reply."""
    return [_rule(f"{rid}-queryable", ["declare_queryable"], "ingress", key_exprs),
            _rule(f"{rid}-queries", ["query"], "egress", key_exprs), _rule(f"{rid}-answers", ["reply"], "ingress", key_exprs)]


def role_rules(run: str, ins: Sequence[Sequence[int]]) -> dict[str, list[dict]]:
    """identity -> its allow rules, for a run whose agent i has in-neighbours ins[i]."""
    base = f"maic/{run}"
    weights, status = f"{base}/learner/weights", f"{base}/learner/status"
    out = {
        "world": _say("world", [f"{base}/world/**"]) + _hear("world", [f"{base}/agent/*/result", status])
                 + _ask("world", [status]) + _alive(base, "world", f"{base}/alive/world/0") + _discover(base, "world"),
        "learner": _say("learner", [weights, status]) + _answer("learner", [weights, status])
                   + _hear("learner", [f"{base}/world/**", f"{base}/learner/trajectories/*"])
                   + _alive(base, "learner", f"{base}/alive/learner/0") + _discover(base, "learner"),
        "supervisor": _alive(base, "supervisor", f"{base}/alive/supervisor/0"),
        "observer": _hear("observer", [f"{base}/**"]) + _ask("observer", [status]) + _alive(base, "observer", None),
    }
    for i, srcs in enumerate(ins):
        rid = f"agent-{i}"
        heard = [f"{base}/world/**", weights, status]
        heard += [f"{base}/agent/{int(j)}/{what}" for j in srcs for what in ("msg", "consensus")]
        out[rid] = (_say(rid, [f"{base}/agent/{i}/**", f"{base}/learner/trajectories/{i}"]) + _hear(rid, heard)
                    + _ask(rid, [weights, status]) + _alive(base, rid, f"{base}/alive/agent/{i}") + _discover(base, rid))
    return out


def access_control(run: str, ins: Sequence[Sequence[int]]) -> dict:
    """The hub's `access_control` config (default deny): one subject and one policy per identity."""
    rules, subjects, policies = [], [], []
    for name, own in role_rules(run, ins).items():
        rules += own
        subjects.append({"id": f"{name}-cert", "cert_common_names": [name]})
        policies.append({"id": f"{name}-policy", "rules": [r["id"] for r in own], "subjects": [f"{name}-cert"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
